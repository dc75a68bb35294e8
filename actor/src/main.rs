//! `actor`: one exploring actor process. Flag parsing only; see the library for the loop.

use anyhow::{Context, Result};
use clap::Parser;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "actor",
    version,
    about = "UBRL actor: explores with the learner's latest weights, feeds the replay service"
)]
struct Cli {
    #[command(flatten)]
    id: cli::ActorId,
    /// The learner's gRPC address (weights, configs, progress reports).
    #[arg(long, default_value = proto::rpc::DEFAULT_LEARNER_ADDR)]
    learner: String,
    /// Push transitions over gRPC to this replay address instead of shared memory (another machine).
    #[arg(long)]
    replay_grpc: Option<String>,
    /// iceoryx2 service of the replay's transition stream (same machine).
    #[arg(long, default_value = replay::ingest::DEFAULT_SERVICE)]
    ipc_service: String,
    #[command(flatten)]
    auth: proto::args::Token,
    #[command(flatten)]
    tls: proto::args::TlsClient,
    /// Transitions per push.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Seconds to wait for the learner's first weights.
    #[arg(long, default_value_t = 60.0)]
    connect_timeout: f64,
    /// Seconds to keep retrying the replay service before giving up.
    #[arg(long, default_value_t = 30.0)]
    replay_timeout: f64,
    /// Episode seed base (default: derived from the run seed, the id and the first weights version).
    #[arg(long)]
    seed: Option<u64>,
    /// Stop after this many frames (default: when the learner reaches its budget).
    #[arg(long)]
    max_frames: Option<u64>,
    /// Write this actor's TensorBoard curve here (deploy/run-local.sh uses runs/NAME/tb/actor-K).
    #[arg(long)]
    tb_dir: Option<std::path::PathBuf>,
    /// Episodes per curve point.
    #[arg(long, default_value_t = actor::curves::DEFAULT_WINDOW)]
    tb_window: u32,
}

fn main() -> Result<()> {
    // First of all: a SIGTERM from here on stops the actor cleanly (flushing what it pushed); one
    // that arrives earlier finds nothing pushed yet.
    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, shutdown.clone()).context("installing signal handlers")?;
    }
    cli::init_tracing();
    let cli = Cli::parse();
    let id = cli.id.resolve().map_err(anyhow::Error::msg)?;
    let opts = actor::ActorOptions {
        id,
        learner: cli.learner,
        link: cli.tls.link(&cli.auth)?,
        transport: match cli.replay_grpc {
            Some(addr) => actor::Transport::Grpc { addr },
            None => actor::Transport::Ipc {
                service: cli.ipc_service,
            },
        },
        batch: cli.batch,
        connect_timeout: Duration::from_secs_f64(cli.connect_timeout),
        replay_timeout: Duration::from_secs_f64(cli.replay_timeout),
        seed: cli.seed,
        max_frames: cli.max_frames,
        tb_dir: cli.tb_dir,
        tb_window: cli.tb_window,
    };
    let s = actor::run(&opts, shutdown).with_context(|| format!("actor {id}"))?;
    tracing::info!(
        "actor {} done ({}): {} frames, {} episodes, {} successes, {} weight swaps, last version {}",
        id,
        s.stopped_by,
        s.frames,
        s.episodes,
        s.successes,
        s.swaps,
        s.last_version
    );
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}
