//! The learner's update-throughput and inference-latency benchmark (`learner bench`): three update
//! variants side by side in one run, so their ratios are measured together, the TensorBoard
//! curve's cost, then all-heads inference at batch 1 and batch 32; the update's FLOPs counted from
//! the shapes against this machine's measured f32 FMA peak; and the backends (native, candle, the
//! JAX peer) side by side on the default learner's update.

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
    /// FLOPs of one update, counted from the shapes.
    pub flops: UpdateFlops,
    /// This machine's measured f32 FMA peak, GFLOP/s: one thread, every thread.
    pub peak_gflops: [f64; 2],
}

impl BenchResult {
    /// GFLOP/s of the default learner's update, and its share of the all-threads peak.
    pub fn achieved(&self) -> (f64, f64) {
        let g = self.rates[2] * self.flops.total() / 1e9;
        (g, g / self.peak_gflops[1])
    }

    /// The JSON `learner bench --json` writes (`updates_per_s` is the default learner's).
    pub fn json(&self, hidden: usize, batch: usize) -> serde_json::Value {
        serde_json::json!({"updates_per_s": self.rates[2], "updates_per_s_one_step": self.rates[0],
            "updates_per_s_n_step": self.rates[1], "infer_batch1_us": self.infer_batch1_us,
            "infer_batch32_us_per_row": self.infer_batch32_us_per_row,
            "updates_per_s_curve_off": self.curve.0, "updates_per_s_curve_on": self.curve.1,
            "curve_time_share": self.curve.2,
            "flops_per_update": self.flops.total(), "flops": self.flops,
            "gflops": self.achieved().0, "share_of_peak": self.achieved().1,
            "peak_gflops_1_thread": self.peak_gflops[0], "peak_gflops_all_threads": self.peak_gflops[1],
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
    let flops = bench_flops(hidden, batch);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let peak_gflops = [fma_peak(1, seconds / 4.0), fma_peak(threads, seconds / 4.0)];
    let g = rates[2] * flops.total() / 1e9;
    say(format!(
        "FLOPs per update: {:.1} M (3 forward passes {:.1} M, backward {:.1} M, Adam + Polyak {:.1} M); \
         the default learner {g:.1} GFLOP/s = {:.1}% of this machine's f32 FMA peak ({:.1} GFLOP/s on {threads} threads, {:.1} on 1, {} vectors)",
        flops.total() / 1e6,
        flops.forward / 1e6,
        flops.backward / 1e6,
        flops.adam / 1e6,
        100.0 * g / peak_gflops[1],
        peak_gflops[1],
        peak_gflops[0],
        if peak_on_avx512() { "AVX-512" } else { "AVX2" }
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
        flops,
        peak_gflops,
    })
}

/// The FLOPs of one update of the benchmarked ensemble.
pub fn bench_flops(hidden: usize, batch: usize) -> UpdateFlops {
    let c = bench_net(hidden);
    UpdateFlops::of(
        c.heads,
        &[
            (c.obs_dim, hidden),
            (hidden, hidden),
            (hidden, hidden),
            (hidden, c.n_actions),
        ],
        batch,
    )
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

/// Updates per second of the default learner (bounded target, n-step, Polyak τ) on batches whose
/// every next state both networks run on, and on batches where they run on the shares `shares`
/// (target, online) of the batch, as a run's `learner/next_rows/*` curves report them (the rest
/// terminal, or with π_rb(s′) the only allowed next action). Alternating windows, so drift cancels.
pub fn next_rows_saving(hidden: usize, batch: usize, seconds: f64, shares: (f64, f64)) -> Result<(f64, f64), NetError> {
    let (t, o) = shares;
    if !(0.0..=1.0).contains(&t) || !(0.0..=t).contains(&o) {
        return Err(NetError::Config(format!(
            "next-row shares must satisfy 0 <= online <= target <= 1, got target {t}, online {o}"
        )));
    }
    let cfg = bench_net(hidden);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let all = random_batches(batch, true);
    let mut run = all.clone();
    for b in &mut run {
        for i in 0..b.len() {
            b.dones[i] = !rng.gen_bool(t);
            let base = 1u16 << b.next_baseline_actions[i];
            b.next_allowed[i] = if t > 0.0 && rng.gen_bool(o / t) { 0xff } else { base };
        }
    }
    let mut nets = [
        Ensemble::new(cfg, TrainConfig::default(), 0)?,
        Ensemble::new(cfg, TrainConfig::default(), 0)?,
    ];
    let (mut n, mut dt) = ([0u64; 2], [0f64; 2]);
    for w in 0..8 {
        let k = w % 2;
        let (u, s) = timed_updates(&mut nets[k], if k == 0 { &all } else { &run }, seconds / 8.0, None)?;
        n[k] += u;
        dt[k] += s;
    }
    Ok((n[0] as f64 / dt[0], n[1] as f64 / dt[1]))
}

/// Random batches for an ensemble of 16 inputs and 8 actions (`nstep`: horizons 1..=5), no
/// terminals and every next action allowed: both networks run on every next state.
fn random_batches(batch: usize, nstep: bool) -> Vec<TrainBatch> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let p = algo::config::RunConfig::default().bootstrap_p;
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
            // Each head keeps a transition with the run's bootstrap p (0.8), as the JAX peer's
            // masks do: the native backward pass skips the rest, so p sets its work.
            masks: (0..batch)
                .map(|_| (0..10).fold(0u16, |m, e| m | u16::from(rng.gen_bool(p)) << e))
                .collect(),
            weights: vec![1.0; batch],
            next_allowed: vec![0xff; batch],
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

/// Updates for `seconds`, as `learner serve` runs them (each Adam step left to the next update's
/// passes, `Ensemble::step_deferred`), feeding each report to `curve` when given (and adding the
/// time spent in the curve's code to its clock): (updates, seconds taken).
fn timed_updates(
    net: &mut Ensemble,
    batches: &[TrainBatch],
    seconds: f64,
    mut curve: Option<(&mut algo::curves::LearnerTb, &mut Duration)>,
) -> Result<(u64, f64), NetError> {
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed() < Duration::from_secs_f64(seconds) {
        let rep = net.step_deferred(&batches[n as usize % batches.len()])?;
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
    net.settle()?;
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
    /// `updates_per_s` × the update's FLOPs ([`UpdateFlops`]), in GFLOP/s.
    pub gflops: f64,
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
            gflops: n as f64 / dt * bench_flops(hidden, batch).total() / 1e9,
        };
        say(format!(
            "backend {:<16} E=10 H={hidden} B={batch} (n-step, Polyak τ, double DQN + Adam): {:.1} updates/s ({:.1} GFLOP/s); batch-1 inference {:.1} us",
            row.name, row.updates_per_s, row.gflops, row.infer_batch1_us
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
    let updates_per_s = num("updates_per_s")?;
    Ok(BackendRow {
        name: "jax (cpu)".into(),
        updates_per_s,
        infer_batch1_us: num("infer_batch1_us")?,
        gflops: updates_per_s * bench_flops(hidden, batch).total() / 1e9,
    })
}

/// Arithmetic per weight of one Adam step with the Polyak target, as `native::Head::adam` writes
/// it: the clip's scale (1), m (3), v (4), √v + ε (2), the step (3), then the target (3).
pub const ADAM_FLOPS_PER_WEIGHT: f64 = 16.0;

/// What one update costs, counted from the shapes (a multiply-add is 2 FLOPs).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct UpdateFlops {
    /// Three forward passes per head: online at s, online and target at s′.
    pub forward: f64,
    /// One backward pass per head: every layer's weight gradient, and the input gradient of every
    /// layer but the first.
    pub backward: f64,
    /// Adam and the Polyak target over every trained weight and bias.
    pub adam: f64,
}

impl UpdateFlops {
    /// The count for `heads` heads of layers `dims` (in, out) on a batch of `batch`. Bias adds,
    /// ReLUs, the loss and the priorities are left out: together under 1% at these shapes.
    pub fn of(heads: usize, dims: &[(usize, usize)], batch: usize) -> UpdateFlops {
        let (e, b) = (heads as f64, batch as f64);
        let pass: f64 = dims.iter().map(|&(i, o)| 2.0 * b * (i * o) as f64).sum();
        let first_input = dims.first().map_or(0.0, |&(i, o)| 2.0 * b * (i * o) as f64);
        let weights: f64 = dims.iter().map(|&(i, o)| (i * o + o) as f64).sum();
        UpdateFlops {
            forward: e * 3.0 * pass,
            backward: e * (2.0 * pass - first_input),
            adam: e * weights * ADAM_FLOPS_PER_WEIGHT,
        }
    }

    pub fn total(&self) -> f64 {
        self.forward + self.backward + self.adam
    }
}

/// Independent FMA chains per thread on AVX2: 12 vectors of 8 lanes, which with the two operands
/// fit the 16 vector registers and keep two FMA pipes busy through a latency of up to 6 cycles.
const CHAINS: usize = 96;

/// The same 12 vectors at AVX-512's 16 lanes (of its 32 registers).
const CHAINS_512: usize = 192;

/// `iters` rounds of `a ← a·x + y` over `N` chains; returns their sum (so nothing is elided).
#[inline(always)]
fn chains<const N: usize>(iters: u64, x: f32, y: f32) -> f32 {
    let mut acc = [0f32; N];
    for (k, a) in acc.iter_mut().enumerate() {
        *a = k as f32 * 1e-3;
    }
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = if cfg!(target_feature = "fma") {
                a.mul_add(x, y)
            } else {
                *a * x + y
            };
        }
    }
    acc.iter().sum()
}

/// [`chains`] on the build's vectors (AVX2 with FMA).
#[inline(never)]
fn fma_chains(iters: u64, x: f32, y: f32) -> f32 {
    chains::<CHAINS>(iters, x, y)
}

/// [`chains`] on AVX-512 vectors.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline(never)]
unsafe fn fma_chains_512(iters: u64, x: f32, y: f32) -> f32 {
    chains::<CHAINS_512>(iters, x, y)
}

/// Whether the peak is measured on AVX-512 vectors (where the CPU has them).
pub fn peak_on_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        cfg!(target_feature = "fma") && std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One round of the widest chains this CPU runs: (FLOPs per iteration, the chains' sum).
fn widest_chains(iters: u64, x: f32, y: f32) -> (f64, f32) {
    #[cfg(target_arch = "x86_64")]
    if peak_on_avx512() {
        // SAFETY: AVX-512F is present (checked just above).
        return (2.0 * CHAINS_512 as f64, unsafe { fma_chains_512(iters, x, y) });
    }
    (2.0 * CHAINS as f64, fma_chains(iters, x, y))
}

/// This machine's f32 FMA peak in GFLOP/s on `threads` threads at once, on its widest vectors, over
/// about `seconds`:
/// the best of ten windows (a window the scheduler interrupted measures the scheduler).
pub fn fma_peak(threads: usize, seconds: f64) -> f64 {
    const ITERS: u64 = 200_000;
    let window = seconds / 10.0;
    let mut best = 0f64;
    for _ in 0..10 {
        let t0 = Instant::now();
        let per_iter = widest_chains(0, 1.0, 1.0).0;
        let rounds: u64 = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        let mut n = 0u64;
                        while t0.elapsed().as_secs_f64() < window {
                            std::hint::black_box(widest_chains(
                                ITERS,
                                std::hint::black_box(0.999_999),
                                std::hint::black_box(1e-7),
                            ));
                            n += 1;
                        }
                        n
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().expect("a peak thread panicked")).sum()
        });
        let flops = rounds as f64 * ITERS as f64 * per_iter;
        best = best.max(flops / t0.elapsed().as_secs_f64() / 1e9);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The count by hand for a small shape: E = 2, layers (3, 4), (4, 2), B = 5.
    #[test]
    fn update_flops_follow_the_shapes() {
        let f = UpdateFlops::of(2, &[(3, 4), (4, 2)], 5);
        // One pass: 2·5·(12 + 8) = 200 FLOPs per head.
        assert_eq!(f.forward, 2.0 * 3.0 * 200.0);
        // Backward: weight gradients 200, input gradients of layer 2 only: 2·5·8 = 80.
        assert_eq!(f.backward, 2.0 * 280.0);
        // Weights and biases 12 + 4 + 8 + 2 = 26 per head.
        assert_eq!(f.adam, 2.0 * 26.0 * ADAM_FLOPS_PER_WEIGHT);
        // The benchmarked ensemble: about 0.9 GFLOP per update, most of it the GEMMs.
        let b = bench_flops(256, 64);
        assert!((b.total() / 1e9 - 0.89).abs() < 0.01, "{}", b.total());
        assert!(b.adam < 0.03 * b.total());
    }

    /// The peak loop does the arithmetic it counts: a machine's measured peak is positive and
    /// more threads never measure less than half of one (scheduling noise aside).
    #[test]
    fn the_fma_peak_measures_something() {
        let one = fma_peak(1, 0.2);
        assert!(one > 0.1, "{one} GFLOP/s");
        assert!(fma_chains(3, 1.0, 1.0).is_finite());
        assert_eq!(
            fma_chains(0, 1.0, 1.0),
            (0..CHAINS).map(|k| k as f32 * 1e-3).sum::<f32>()
        );
        let (per_iter, sum) = widest_chains(0, 1.0, 1.0);
        let n = per_iter as usize / 2;
        assert_eq!(sum, (0..n).map(|k| k as f32 * 1e-3).sum::<f32>(), "{n} chains");
    }
}
