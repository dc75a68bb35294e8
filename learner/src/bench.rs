//! The learner's update-throughput and inference-latency benchmark (`learner bench`): three update
//! variants side by side in one run, so their ratios are measured together, the TensorBoard
//! curve's cost, then all-heads inference at batch 1 and batch 32; and the backends (native,
//! candle, the JAX peer) side by side on the default learner's update.

use algo::net::{BackendKind, DeviceSpec, Ensemble, NetConfig, NetError, TrainConfig};
use algo::td::{TargetMode, TrainBatch};
use rand::{Rng, SeedableRng};
use std::time::{Duration, Instant};

/// What one run measured.
#[derive(Clone, Debug)]
pub struct BenchResult {
    /// Updates per second: one-step with hard copies, n-step with hard copies, n-step with Polyak τ.
    pub rates: [f64; 3],
    /// Updates per second of the default learner without and with the TensorBoard curve
    /// (a point every 50 updates), measured in alternating windows.
    pub curve: (f64, f64, f64),
    pub infer_batch1_us: f64,
    pub infer_batch32_us_per_row: f64,
}

impl BenchResult {
    /// The JSON `learner bench --json` writes (`updates_per_s` is the default learner's).
    pub fn json(&self, hidden: usize, batch: usize) -> serde_json::Value {
        serde_json::json!({"updates_per_s": self.rates[2], "updates_per_s_one_step": self.rates[0],
            "updates_per_s_n_step": self.rates[1], "infer_batch1_us": self.infer_batch1_us,
            "infer_batch32_us_per_row": self.infer_batch32_us_per_row,
            "updates_per_s_curve_off": self.curve.0, "updates_per_s_curve_on": self.curve.1,
            "curve_time_share": self.curve.2,
            "heads": 10, "hidden": hidden, "batch": batch,
            "threads": std::thread::available_parallelism().map_or(1, |n| n.get())})
    }
}

/// Run the benchmark for about `seconds` (plus up to 6 s of inference), reporting each figure to
/// `say` as it is measured.
pub fn run(hidden: usize, batch: usize, seconds: f64, say: &mut dyn FnMut(String)) -> Result<BenchResult, NetError> {
    let cfg = bench_net(hidden);
    // Three variants side by side, so their ratios come from one run: one-step targets with hard
    // target copies (the old learner), n-step records (γ^n per transition), and n-step with a
    // Polyak-averaged target (one more pass over the weights per update).
    let variants = [
        ("one-step, hard copies", false, 0.0),
        ("n-step, hard copies", true, 0.0),
        ("n-step, Polyak τ", true, 0.005),
    ];
    let mut rates = [0.0; 3];
    for (k, (name, nstep, tau)) in variants.into_iter().enumerate() {
        let train = TrainConfig {
            target_mode: TargetMode::Double,
            target_tau: tau,
            ..Default::default()
        };
        rates[k] = bench_updates(cfg, train, batch, nstep, seconds / 3.0)?;
        say(format!(
            "ensemble update E=10 H={hidden} B={batch} (double DQN + Adam, {name}): {:.1} updates/s",
            rates[k]
        ));
    }
    say(format!(
        "n-step / one-step: {:.3}; n-step + Polyak / one-step: {:.3}",
        rates[1] / rates[0],
        rates[2] / rates[0]
    ));
    let curve = curve_overhead(hidden, batch, seconds / 3.0)?;
    say(format!(
        "with the TensorBoard curve (a point every {} updates): {:.1} vs {:.1} updates/s without ({:+.2}%); time in the curve's own code {:.4}%",
        algo::curves::DEFAULT_EVERY,
        curve.1,
        curve.0,
        100.0 * (curve.1 / curve.0 - 1.0),
        100.0 * curve.2
    ));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let net = Ensemble::new(cfg, TrainConfig::default(), 0)?;
    let x: Vec<f32> = (0..16).map(|_| rng.gen()).collect();
    for _ in 0..100 {
        net.q(&x)?;
    }
    let window = Duration::from_secs_f64(seconds.min(3.0));
    let (t0, mut k) = (Instant::now(), 0);
    while t0.elapsed() < window {
        std::hint::black_box(net.q(&x)?);
        k += 1;
    }
    let infer_batch1_us = t0.elapsed().as_secs_f64() * 1e6 / k as f64;
    say(format!("batch-1 inference, all heads: {infer_batch1_us:.1} us"));
    // What a lockstep evaluation does: one pass over the weights for 32 episodes' states.
    let xs: Vec<f32> = (0..32 * 16).map(|_| rng.gen()).collect();
    let (t0, mut k) = (Instant::now(), 0);
    while t0.elapsed() < window {
        std::hint::black_box(net.q_rows(&xs)?);
        k += 1;
    }
    let infer_batch32_us_per_row = t0.elapsed().as_secs_f64() * 1e6 / (32 * k) as f64;
    say(format!(
        "batch-32 inference, all heads: {infer_batch32_us_per_row:.1} us per row"
    ));
    Ok(BenchResult {
        rates,
        curve,
        infer_batch1_us,
        infer_batch32_us_per_row,
    })
}

/// The benchmarked ensemble: ten heads of width `hidden`, 16 inputs, 8 actions, no prior.
fn bench_net(hidden: usize) -> NetConfig {
    NetConfig {
        heads: 10,
        hidden,
        obs_dim: 16,
        n_actions: 8,
        input_affine: algo::net::identity_input(),
        prior_scale: 0.0,
        prior_hidden: algo::net::PRIOR_HIDDEN,
    }
}

/// Random batches for an ensemble of `cfg.obs_dim` inputs and 8 actions (`nstep`: horizons 1..=5).
fn random_batches(batch: usize, nstep: bool) -> Vec<TrainBatch> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    (0..16)
        .map(|_| TrainBatch {
            states: (0..batch * 16).map(|_| rng.gen()).collect(),
            next_states: (0..batch * 16).map(|_| rng.gen()).collect(),
            actions: (0..batch).map(|_| rng.gen_range(0..8)).collect(),
            rewards: (0..batch).map(|_| rng.gen()).collect(),
            dones: vec![false; batch],
            next_baseline_actions: (0..batch).map(|_| rng.gen_range(0..8)).collect(),
            horizons: if nstep {
                (0..batch).map(|_| rng.gen_range(1..=5)).collect()
            } else {
                Vec::new()
            },
            masks: (0..batch).map(|_| rng.gen::<u16>() & 0x3ff).collect(),
            weights: vec![1.0; batch],
            next_allowed: Vec::new(),
        })
        .collect()
}

/// Updates per second of an E = 10 ensemble on random batches (`nstep`: horizons 1..=5).
fn bench_updates(cfg: NetConfig, train: TrainConfig, batch: usize, nstep: bool, seconds: f64) -> Result<f64, NetError> {
    let mut net = Ensemble::new(cfg, train, 0)?;
    let batches = random_batches(batch, nstep);
    for b in batches.iter().take(3) {
        net.step(b)?;
    }
    let (n, dt) = timed_updates(&mut net, &batches, seconds, None)?;
    Ok(n as f64 / dt)
}

/// Updates for `seconds`, feeding each report to `curve` when given (and adding the time spent in
/// the curve's code to its clock): (updates, seconds taken).
fn timed_updates(
    net: &mut Ensemble,
    batches: &[TrainBatch],
    seconds: f64,
    mut curve: Option<(&mut algo::curves::LearnerTb, &mut Duration)>,
) -> Result<(u64, f64), NetError> {
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed() < Duration::from_secs_f64(seconds) {
        let rep = net.step(&batches[n as usize % batches.len()])?;
        n += 1;
        if let Some((tb, spent)) = curve.as_mut() {
            let t = Instant::now();
            if tb.add(&rep, net.updates) {
                let p = algo::curves::RunPoint {
                    frames: net.updates * 2,
                    updates: net.updates,
                    ..Default::default()
                };
                tb.write(&p)
                    .map_err(|e| NetError::Config(format!("tensorboard curve: {e}")))?;
            }
            **spent += t.elapsed();
        }
    }
    Ok((n, t0.elapsed().as_secs_f64()))
}

/// The TensorBoard curve's cost on the default learner's updates: updates/s without and with a
/// point every `DEFAULT_EVERY` updates, in alternating windows (so drift cancels), and the share
/// of the "with" windows' time spent in the curve's own code (timed around it, so machine noise
/// does not blur it). Returns (without, with, share).
pub fn curve_overhead(hidden: usize, batch: usize, seconds: f64) -> Result<(f64, f64, f64), NetError> {
    let cfg = bench_net(hidden);
    let train = TrainConfig {
        target_mode: TargetMode::Double,
        ..Default::default()
    };
    let mut net = Ensemble::new(cfg, train, 0)?;
    let batches = random_batches(batch, true);
    let dir = std::env::temp_dir().join(format!("ubrl-bench-curve-{}", std::process::id()));
    let io = |e: tfevents::TfEventsError| NetError::Config(format!("tensorboard curve: {e}"));
    let mut tb = algo::curves::LearnerTb::create(&dir, algo::curves::DEFAULT_EVERY, 0)
        .map_err(io)?
        .expect("a curve every DEFAULT_EVERY updates");
    let (mut off, mut on) = ((0u64, 0f64), (0u64, 0f64));
    let mut spent = Duration::ZERO;
    let window = seconds / 16.0;
    for w in 0..16 {
        let curve = (w % 2 == 1).then_some((&mut tb, &mut spent));
        let r = timed_updates(&mut net, &batches, window, curve)?;
        let acc = if w % 2 == 1 { &mut on } else { &mut off };
        (acc.0, acc.1) = (acc.0 + r.0, acc.1 + r.1);
    }
    drop(tb);
    let _ = std::fs::remove_dir_all(&dir);
    Ok((off.0 as f64 / off.1, on.0 as f64 / on.1, spent.as_secs_f64() / on.1))
}

/// One row of the backends' side-by-side table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BackendRow {
    /// `native`, `candle (cpu)`, `candle (cuda:0)`, `jax …`.
    pub name: String,
    /// The default learner's update: n-step records, Polyak τ, Double DQN, Adam.
    pub updates_per_s: f64,
    pub infer_batch1_us: f64,
}

/// The default learner's updates/s and batch-1 all-heads inference on each of `backends`, one
/// after another in this process, from the same initial weights and batches.
pub fn backends(
    hidden: usize,
    batch: usize,
    seconds: f64,
    backends: &[(BackendKind, DeviceSpec)],
    say: &mut dyn FnMut(String),
) -> Result<Vec<BackendRow>, NetError> {
    let cfg = bench_net(hidden);
    let train = TrainConfig {
        target_mode: TargetMode::Double,
        ..Default::default()
    };
    let batches = random_batches(batch, true);
    let mut rows = Vec::new();
    for &(kind, device) in backends {
        let mut net = Ensemble::new(cfg, train, 0)?.on_backend(kind, device)?;
        for b in batches.iter().take(3) {
            net.step(b)?;
        }
        let (n, dt) = timed_updates(&mut net, &batches, seconds, None)?;
        let x = &batches[0].states[..16];
        let (t0, mut k) = (Instant::now(), 0u64);
        while t0.elapsed() < Duration::from_secs_f64(seconds.clamp(0.2, 3.0)) {
            std::hint::black_box(net.q(x)?);
            k += 1;
        }
        let row = BackendRow {
            name: match kind {
                BackendKind::Native => "native".into(),
                BackendKind::Candle => format!("candle ({device})"),
            },
            updates_per_s: n as f64 / dt,
            infer_batch1_us: t0.elapsed().as_secs_f64() * 1e6 / k.max(1) as f64,
        };
        say(format!(
            "backend {:<16} E=10 H={hidden} B={batch} (n-step, Polyak τ, double DQN + Adam): {:.1} updates/s; batch-1 inference {:.1} us",
            row.name, row.updates_per_s, row.infer_batch1_us
        ));
        rows.push(row);
    }
    Ok(rows)
}

/// The JAX peer benchmark (`../shared/peers/jax_ensemble.py`) on the same shapes, run by `python`;
/// its last output line is a JSON object with `updates_per_s` and `infer_batch1_us`.
pub fn jax_peer(
    python: &std::path::Path,
    script: &std::path::Path,
    hidden: usize,
    batch: usize,
) -> Result<BackendRow, String> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(format!("10,16,{hidden},8,{batch}"))
        .output()
        .map_err(|e| format!("cannot run {} {}: {e}", python.display(), script.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = err.lines().rev().take(3).collect();
        return Err(format!("the JAX peer failed ({}): {}", out.status, tail.join(" / ")));
    }
    let last = stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or("");
    let v: serde_json::Value =
        serde_json::from_str(last).map_err(|e| format!("the JAX peer printed no JSON line ({e}): {last:?}"))?;
    let num = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| format!("the JAX peer's JSON has no number {k:?}: {last}"))
    };
    Ok(BackendRow {
        name: "jax (cpu)".into(),
        updates_per_s: num("updates_per_s")?,
        infer_batch1_us: num("infer_batch1_us")?,
    })
}
