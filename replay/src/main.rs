//! `replay`: the prioritized replay service (`serve`), a synthetic actor for tests and load
//! (`synth`), a stats probe (`stats`) and the benchmarks (`bench`). Flag parsing only; the work is in
//! the `replay` library.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use replay::ingest::{IngestConfig, Publisher};
use replay::service::{self, ServeConfig};
use std::io::Write;
use std::path::PathBuf;

mod bench;

#[derive(Parser)]
#[command(name = "replay", version, about = "Prioritized replay service for ubrl")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the service: iceoryx2 ingest + gRPC (Sample, UpdatePriorities, Stats, Push).
    Serve(Box<ServeArgs>),
    /// Synthetic actor: publish N valid transitions over iceoryx2 (tests and load generation).
    Synth(SynthArgs),
    /// Print the service's Stats as JSON.
    Stats {
        /// gRPC address of the service.
        #[arg(long, default_value = proto::rpc::DEFAULT_REPLAY_ADDR)]
        addr: String,
        #[command(flatten)]
        auth: proto::args::Token,
        #[command(flatten)]
        tls: proto::args::TlsClient,
    },
    /// Buffer, ingest and gRPC benchmarks.
    Bench {
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Items stored for the sample+update benchmark.
        #[arg(long, default_value_t = 1_000_000)]
        stored: usize,
        /// Transitions per actor process in the ingest benchmark.
        #[arg(long, default_value_t = 1_000_000)]
        ingest_per_actor: u64,
        /// Actor processes in the ingest benchmark.
        #[arg(long, default_value_t = 4)]
        actors: u32,
    },
}

#[derive(clap::Args)]
struct SynthArgs {
    /// Actor id stamped on every transition.
    #[arg(long)]
    actor_id: u32,
    /// Number of transitions to publish.
    #[arg(long)]
    count: u64,
    /// Transitions per shared-memory sample.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value = replay::ingest::DEFAULT_SERVICE)]
    ipc_service: String,
    /// Observation length of the generated transitions.
    #[arg(long, default_value_t = sim::Config::default().obs_dim())]
    obs_dim: usize,
    /// Make every G-th transition invalid (NaN reward) to exercise validation; 0 = never.
    #[arg(long, default_value_t = 0)]
    garbage_every: u64,
    /// Pause this many microseconds after each batch (0 = as fast as possible).
    #[arg(long, default_value_t = 0)]
    pause_us: u64,
    /// Give up after this many seconds of the service not taking a batch.
    #[arg(long, default_value_t = 2.0)]
    block_timeout: f64,
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Service config (TOML; see ServeConfig). Flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Scenario config whose observation size and action count valid transitions must have.
    #[arg(long)]
    scenario_config: Option<PathBuf>,
    /// gRPC listen address (loopback unless told otherwise; port 0 picks a free port).
    #[arg(long)]
    grpc_addr: Option<std::net::SocketAddr>,
    #[command(flatten)]
    auth: proto::args::Token,
    #[command(flatten)]
    tls: proto::args::TlsServer,
    /// iceoryx2 service name of the transition stream.
    #[arg(long)]
    ipc_service: Option<String>,
    /// Transitions the buffer holds (FIFO eviction beyond).
    #[arg(long)]
    capacity: Option<usize>,
    /// Transitions that must have been inserted before the first Sample is served.
    #[arg(long)]
    min_size_to_sample: Option<u64>,
    /// Snapshot file, written every --snapshot-every inserts and on SIGTERM.
    #[arg(long)]
    snapshot: Option<PathBuf>,
    /// Write the snapshot every this many inserts.
    #[arg(long)]
    snapshot_every: Option<u64>,
    /// Load the buffer from --snapshot before serving (refused if it is truncated or corrupt);
    /// with no snapshot there yet (a first start under an orchestrator), start empty.
    #[arg(long)]
    restore: bool,
    /// Serve Prometheus metrics at http://ADDR/metrics (off unless given; non-loopback needs
    /// --token, which every scrape must then present).
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
}

fn serve_config(a: &ServeArgs) -> Result<ServeConfig> {
    let mut cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<ServeConfig>(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => ServeConfig::default(),
    };
    if let Some(p) = &a.scenario_config {
        let sc = files::load_scenario(p).with_context(|| format!("loading scenario config {}", p.display()))?;
        cfg.obs_dim = sc.obs_dim();
        cfg.n_actions = sc.n_actions();
    }
    if let Some(v) = a.grpc_addr {
        cfg.grpc_addr = v;
    }
    if let Some(v) = a.auth.resolve()? {
        cfg.token = Some(v);
    }
    if a.tls.tls_cert.is_some() || a.tls.tls_key.is_some() {
        cfg.tls_cert = a.tls.tls_cert.clone();
        cfg.tls_key = a.tls.tls_key.clone();
    }
    cfg.insecure |= a.auth.insecure;
    if let Some(v) = &a.ipc_service {
        cfg.ipc_service = v.clone();
    }
    if let Some(v) = a.capacity {
        cfg.capacity = v;
    }
    if let Some(v) = a.min_size_to_sample {
        cfg.min_size_to_sample = v;
    }
    if let Some(v) = &a.snapshot {
        cfg.snapshot = Some(v.clone());
    }
    if let Some(v) = a.snapshot_every {
        cfg.snapshot_every = v;
    }
    if let Some(v) = a.metrics {
        cfg.metrics = Some(v);
    }
    if a.restore && cfg.snapshot.is_none() {
        bail!("--restore needs --snapshot FILE (or `snapshot` in the config)");
    }
    cfg.validate()?;
    Ok(cfg)
}

async fn serve(a: ServeArgs) -> Result<()> {
    // Before anything else: a SIGTERM that arrives while the service starts (or right after its
    // ready line) is then a clean shutdown, not the default action's instant death without a
    // final snapshot (a test that stopped the service as soon as it was ready caught that).
    use tokio::signal::unix::{signal, SignalKind};
    let (mut term, mut int) = (signal(SignalKind::terminate())?, signal(SignalKind::interrupt())?);
    let cfg = serve_config(&a)?;
    let restore_from = match cfg.snapshot.clone().filter(|_| a.restore) {
        Some(p) if !p.exists() => {
            tracing::info!("--restore: no snapshot at {} yet, starting empty", p.display());
            None
        }
        other => other,
    };
    let running = service::start(cfg.clone(), restore_from.as_deref()).await?;
    {
        let st = running.shared.lock().unwrap();
        if restore_from.is_some() {
            tracing::info!(items = st.buffer.len(), "restored from snapshot");
        }
    }
    println!(
        "replay ready: grpc {} iceoryx2 {} (obs_dim {}, {} actions, capacity {})",
        running.grpc_addr, cfg.ipc_service, cfg.obs_dim, cfg.n_actions, cfg.capacity
    );
    if let Some(m) = running.metrics_url() {
        println!("replay metrics on {m}");
    }
    std::io::stdout().flush()?;
    tokio::select! {
        _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        _ = int.recv() => tracing::info!("interrupt: shutting down"),
    }
    let stats = running.shared.lock().unwrap().stats_reply();
    running.shutdown().await?;
    println!(
        "replay stopped: {} stored, {} inserted, {} sampled, {} lost, {} snapshots, {} refused calls, {} refused TLS handshakes",
        stats.size,
        stats.inserted,
        stats.sampled,
        stats.lost,
        stats.snapshots_written + cfg.snapshot.is_some() as u64,
        stats.refused_calls.values().sum::<u64>(),
        stats.refused_by_code.get(proto::rpc::TLS_REFUSAL).copied().unwrap_or(0)
    );
    Ok(())
}

fn synth(a: SynthArgs) -> Result<()> {
    let SynthArgs {
        actor_id,
        count,
        batch,
        ipc_service,
        obs_dim,
        garbage_every,
        pause_us,
        block_timeout,
    } = a;
    let cfg = IngestConfig {
        service: ipc_service,
        max_batch: batch,
        block_timeout: std::time::Duration::from_secs_f64(block_timeout),
        ..Default::default()
    };
    let mut p = Publisher::connect(cfg, actor_id).context("connecting to the replay service")?;
    let mut buf = Vec::with_capacity(batch);
    let mut sent = 0u64;
    let t0 = std::time::Instant::now();
    while sent < count {
        buf.clear();
        let n = ((count - sent) as usize).min(batch);
        for i in 0..n as u64 {
            let seq = sent + i;
            let mut t = replay_core::synth::transition(actor_id, seq, obs_dim);
            if garbage_every > 0 && (seq + 1).is_multiple_of(garbage_every) {
                t.reward = f32::NAN;
            }
            buf.push(t);
        }
        p.push_batch(&buf)
            .with_context(|| format!("pushing transitions {sent}..{}", sent + n as u64))?;
        sent += n as u64;
        if pause_us > 0 {
            std::thread::sleep(std::time::Duration::from_micros(pause_us));
        }
    }
    p.flush(std::time::Duration::from_secs(10))
        .context("waiting for the service to acknowledge everything")?;
    println!(
        "synth {actor_id} sent {sent} in {:.3} s, all acknowledged ({} retries, {} dead nodes cleaned)",
        t0.elapsed().as_secs_f64(),
        p.retries,
        p.dead_nodes_cleaned
    );
    Ok(())
}

fn main() -> Result<()> {
    cli::init_tracing();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Serve(a) => tokio::runtime::Runtime::new()?.block_on(serve(*a)),
        Cmd::Synth(a) => synth(a),
        Cmd::Stats { addr, auth, tls } => tokio::runtime::Runtime::new()?.block_on(async {
            let mut c = replay::client::connect_with(&addr, &tls.link(&auth)?).await?;
            let s = c.stats(proto::replay::StatsRequest {}).await?.into_inner();
            println!("{}", stats_json(&s));
            Ok(())
        }),
        Cmd::Bench {
            json,
            stored,
            ingest_per_actor,
            actors,
        } => bench::run(json, stored, ingest_per_actor, actors),
    }
}

pub fn stats_json(s: &proto::replay::StatsReply) -> serde_json::Value {
    serde_json::json!({
        "size": s.size, "capacity": s.capacity, "inserted": s.inserted, "sampled": s.sampled,
        "evicted": s.evicted, "priority_updates": s.priority_updates, "stale_updates": s.stale_updates,
        "rejected": s.rejected, "lost": s.lost, "received_ipc": s.received_ipc,
        "received_grpc": s.received_grpc, "actors_seen": s.actors_seen,
        "snapshots_written": s.snapshots_written, "total_priority": s.total_priority,
        "dead_nodes_cleaned": s.dead_nodes_cleaned, "duplicates": s.duplicates,
        "refused_calls": s.refused_calls,
        "refused_by_code": s.refused_by_code,
    })
}
