//! `replay bench`: buffer throughput at 1M stored, end-to-end ingest from actor processes over
//! iceoryx2, and `Sample` round trips over loopback gRPC. Prints figures and optionally writes JSON.

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay::service::{self, ServeConfig};
use replay_core::{Batch, BufferConfig, PrioritizedBuffer};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

pub fn run(json: Option<PathBuf>, stored: usize, per_actor: u64, actors: u32) -> Result<()> {
    if stored < 64 {
        bail!("--stored must be at least 64");
    }
    let (inserts_per_s, sample_update) = buffer(stored)?;
    let rt = tokio::runtime::Runtime::new()?;
    let total = per_actor * actors as u64;
    let (running, ingest_rate, ingest_lost) = ingest(&rt, per_actor, actors)?;
    let (p50, p99) = grpc(&rt, &running.grpc_addr.to_string())?;
    rt.block_on(running.shutdown())?;
    if let Some(p) = json {
        let v = serde_json::json!({
            "sample_update_batches_per_s": sample_update,
            "inserts_per_s": inserts_per_s,
            "stored": stored,
            "ingest_transitions_per_s": ingest_rate,
            "ingest_lost": ingest_lost,
            "ingest_actors": actors,
            "ingest_transitions": total,
            "grpc_sample64_p50_us": p50,
            "grpc_sample64_p99_us": p99,
        });
        std::fs::write(&p, serde_json::to_vec_pretty(&v)?).with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// The buffer alone: inserts in chunks of 64, then sample(64) + update at `stored` items.
/// Returns (inserts/s, batches/s).
fn buffer(stored: usize) -> Result<(f64, f64)> {
    // Inserts with priorities, as cpprb_bench.py does.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut buf = PrioritizedBuffer::new(BufferConfig {
        capacity: stored,
        alpha: 0.6,
        eps: 1e-6,
    })?;
    let chunk: Vec<replay_core::Transition> = (0..64)
        .map(|i| {
            let mut t = replay_core::synth::transition(0, i, 28);
            t.init_priority = rng.gen::<f32>() + 0.01;
            t
        })
        .collect();
    let n_ins = 200_000.min(stored);
    let t0 = Instant::now();
    for _ in 0..n_ins / 64 {
        buf.insert_batch(&chunk);
    }
    let inserts_per_s = (n_ins / 64 * 64) as f64 / t0.elapsed().as_secs_f64();
    while buf.len() < stored {
        buf.insert_batch(&chunk[..(stored - buf.len()).min(64)]);
    }
    println!("buffer insert (chunks of 64): {inserts_per_s:.0} transitions/s");

    let mut batch = Batch::default();
    let mut prios = vec![0f32; 64];
    for _ in 0..1000 {
        buf.sample_into(64, 0.4, &mut rng, &mut batch)?;
    }
    let t0 = Instant::now();
    let mut k = 0u64;
    while t0.elapsed() < Duration::from_secs(3) {
        for _ in 0..100 {
            buf.sample_into(64, 0.4, &mut rng, &mut batch)?;
            for p in prios.iter_mut() {
                *p = rng.gen::<f32>() + 0.01;
            }
            buf.update_priorities(&batch.keys, &prios)?;
        }
        k += 100;
    }
    let sample_update = k as f64 / t0.elapsed().as_secs_f64();
    println!(
        "buffer sample(64)+update at {} stored: {sample_update:.0} batches/s",
        buf.len()
    );

    Ok((inserts_per_s, sample_update))
}

/// `actors` synthetic actor processes → iceoryx2 → a service started here. Returns the running
/// service, the ingest rate and the transitions lost.
fn ingest(rt: &tokio::runtime::Runtime, per_actor: u64, actors: u32) -> Result<(service::Running, f64, u64)> {
    let name = format!("ubrl/bench/{}", std::process::id());
    let total = per_actor * actors as u64;
    let cfg = ServeConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        ipc_service: name.clone(),
        capacity: 1_000_000,
        min_size_to_sample: 64,
        ..Default::default()
    };
    let running = rt.block_on(service::start(cfg, None))?;
    let exe = std::env::current_exe()?;
    let t0 = Instant::now();
    let mut children = Vec::new();
    for a in 0..actors {
        children.push(
            Command::new(&exe)
                .args(["synth", "--actor-id", &a.to_string(), "--count", &per_actor.to_string()])
                .args(["--ipc-service", &name, "--batch", "64"])
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .context("spawning a synthetic actor")?,
        );
    }
    let mut ok = true;
    for c in children {
        let out = c.wait_with_output()?;
        ok &= out.status.success();
        print!("  {}", String::from_utf8_lossy(&out.stdout));
    }
    loop {
        let st = running.shared.lock().unwrap().stats_reply();
        if st.inserted + st.rejected.values().sum::<u64>() >= total || t0.elapsed() > Duration::from_secs(120) {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let ingest_secs = t0.elapsed().as_secs_f64();
    let st = running.shared.lock().unwrap().stats_reply();
    let ingest_lost = st.lost + total.saturating_sub(st.inserted);
    let ingest_rate = st.inserted as f64 / ingest_secs;
    println!(
        "ingest: {actors} actor processes -> service: {} of {total} transitions in {ingest_secs:.2} s = {ingest_rate:.0}/s, lost {ingest_lost}",
        st.inserted
    );
    if !ok {
        bail!("a synthetic actor failed");
    }
    Ok((running, ingest_rate, ingest_lost))
}

/// gRPC Sample(64) round trips over loopback: (p50, p99) in µs.
fn grpc(rt: &tokio::runtime::Runtime, addr: &str) -> Result<(f64, f64)> {
    let (p50, p99) = rt.block_on(async {
        let mut c = replay::client::connect(addr, None).await?;
        let mut lat = Vec::with_capacity(3000);
        for i in 0..3200 {
            let t = Instant::now();
            let r = c
                .sample(proto::replay::SampleRequest {
                    batch_size: 64,
                    beta: 0.4,
                    wait_ms: 1000,
                })
                .await?
                .into_inner();
            if i >= 200 {
                lat.push(t.elapsed().as_secs_f64() * 1e6);
            }
            anyhow::ensure!(r.keys.len() == 64, "short batch");
        }
        lat.sort_by(f64::total_cmp);
        anyhow::Ok((lat[lat.len() / 2], lat[lat.len() * 99 / 100]))
    })?;
    println!("grpc Sample(64) round trip: p50 {p50:.0} us, p99 {p99:.0} us");
    Ok((p50, p99))
}
