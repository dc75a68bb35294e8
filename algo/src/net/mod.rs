//! The ten-head ensemble Q-network (paper section III.C / IV.B.5) and its update, on one of two
//! backends behind one interface (`backend`): `native` (the default), forward and backward passes
//! written out over strided GEMMs (`gemm` and `matrixmultiply`, so every transpose is free), heads in
//! parallel; and `candle`, the heads built from candle-nn `Linear` layers over a `VarMap` named as
//! the checkpoint, its loss from candle ops and autograd, on the CPU or a CUDA device. Both use an
//! Adam whose moments we own (so they go into checkpoints). The checkpoint is one safetensors
//! file whose tensors are named by path, `online.fc{l}.weight` `[E, in, out]` /
//! `online.fc{l}.bias` `[E, out]` (and `target.…`, `adam_m.…`, `adam_v.…`), so the file reads as
//! the network it is and loads anywhere. (On this CPU's shapes the native backend is several times
//! faster: README, "Learner backends".)
//!
//! Initialisation (uniform, so untrained heads disagree): hidden layers U(±sqrt(6/in)) (He-uniform
//! for ReLU) with biases U(±1/sqrt(in)); the output layer U(±1/sqrt(H)) with biases U(0, 1). The
//! measured variance across heads of an untrained ensemble's Q-values is far above σ_thres = 0.05
//! (`untrained_heads_disagree` checks > 0.1). Every backend starts from the native draw.

mod backend;
mod candle;
mod checkpoint;
mod kernels;
mod native;

pub use backend::{BackendKind, DeviceSpec};

use crate::td::{self, TargetMode, TrainBatch};

#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("invalid network config: {0}")]
    Config(String),
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: String, reason: String },
}

/// Which tensors a byte image holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Parts {
    /// Online, target and both Adam moments (a checkpoint).
    All,
    /// The online networks only (a weight broadcast).
    Online,
}

/// Shape of the ensemble and of its training.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    pub heads: usize,
    pub hidden: usize,
    pub obs_dim: usize,
    pub n_actions: usize,
    /// Fixed map `a·x + b` applied to observation number `k` before the first layer (only the first
    /// `obs_dim` entries are used). Part of the network's definition, not learned.
    #[serde(default = "identity_input")]
    pub input_affine: [[f32; 2]; OBS_MAX],
    /// Randomised prior functions (Osband et al. 2018): each head's Q is its trained network plus
    /// `prior_scale` times a fixed, randomly initialised network of width `prior_hidden` that is
    /// never trained. Training can only correct the prior where there is data, so heads keep
    /// disagreeing where there is none; 0 switches the prior off.
    #[serde(default)]
    pub prior_scale: f32,
    #[serde(default = "prior_hidden_default")]
    pub prior_hidden: usize,
}

/// Width of the prior networks unless a config says otherwise.
pub const PRIOR_HIDDEN: usize = 32;

fn prior_hidden_default() -> usize {
    PRIOR_HIDDEN
}

/// Observation numbers the network accepts at most (defined once, by the simulator's observation).
pub use sim::OBS_MAX;

/// The identity input map.
pub fn identity_input() -> [[f32; 2]; OBS_MAX] {
    [[1.0, 0.0]; OBS_MAX]
}

/// Optimizer and TD settings (paper Table I; Adam ε and clipping from the authors' code).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub lr: f64,
    pub gamma: f32,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
    /// Copy online → target every this many updates (when `target_tau` is 0).
    pub target_every: u64,
    /// Polyak averaging: after every update target ← target + τ·(online − target). 0 = hard copies
    /// every `target_every` updates.
    pub target_tau: f64,
    pub target_mode: TargetMode,
    /// TD targets are clipped into this range. Rewards are 0 or 1 and only terminal (paper Table II),
    /// so every true Q-value lies in [0, 1]; without the clip, bootstrapping at γ = 0.995 drifted to
    /// Q ≈ 3 within 20k frames in Double-DQN mode.
    pub q_bounds: [f32; 2],
    /// The bounded target's count: N_t(s', a) must reach this for a to be a candidate next action
    /// of the backup. Named `bound_n_thres` in older configs.
    #[serde(alias = "bound_n_thres")]
    pub target_n_thres: u32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            lr: 5e-4,
            gamma: 0.995,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-4,
            grad_clip: 10.0,
            target_every: 1000,
            target_tau: 0.005,
            target_mode: TargetMode::Bounded,
            q_bounds: [0.0, 1.0],
            target_n_thres: 40,
        }
    }
}

pub const LAYERS: usize = 4;

/// One head: weights `w[l]` row-major `[in, out]`, biases `b[l]` `[out]`.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadParams {
    pub w: Vec<Vec<f32>>,
    pub b: Vec<Vec<f32>>,
}

impl HeadParams {
    fn zeros(dims: &[(usize, usize); LAYERS]) -> HeadParams {
        HeadParams {
            w: dims.iter().map(|&(i, o)| vec![0.0; i * o]).collect(),
            b: dims.iter().map(|&(_, o)| vec![0.0; o]).collect(),
        }
    }
}

fn dims(cfg: &NetConfig) -> [(usize, usize); LAYERS] {
    dims_h(cfg, cfg.hidden)
}

fn dims_h(cfg: &NetConfig, h: usize) -> [(usize, usize); LAYERS] {
    [(cfg.obs_dim, h), (h, h), (h, h), (h, cfg.n_actions)]
}

/// What every head's forward/backward pass of one step shares.
struct Pass {
    cfg: NetConfig,
    mode: TargetMode,
    bounds: [f32; 2],
    discounts: Vec<f32>,
}

/// One Adam step's constants (bias correction folded into the step size).
#[derive(Clone, Copy, Debug)]
struct Adam {
    lr_t: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    /// Gradient-clip factor.
    scale: f32,
    tau: f32,
}

impl Adam {
    fn at(tc: &TrainConfig, t: u64, scale: f32) -> Adam {
        let t = t as i32;
        Adam {
            lr_t: (tc.lr * (1.0 - tc.adam_beta2.powi(t)).sqrt() / (1.0 - tc.adam_beta1.powi(t))) as f32,
            b1: tc.adam_beta1 as f32,
            b2: tc.adam_beta2 as f32,
            eps: tc.adam_eps as f32,
            scale,
            tau: tc.target_tau as f32,
        }
    }
}

/// What one update reports.
#[derive(Clone, Debug, Default)]
pub struct StepReport {
    pub loss: f32,
    /// New priorities: mean over the masked heads of |TD error|, + 1e-6, per transition.
    pub priorities: Vec<f32>,
    pub grad_norm: f32,
    /// Mean importance-sampling weight of the batch.
    pub mean_weight: f32,
    /// Mean |TD error| over the (head, transition) pairs the heads read (`td::head_reads`: the
    /// head's bootstrap mask keeps the transition, or no head's does).
    pub mean_abs_td: f32,
    /// Each head's loss (`loss` is their sum).
    pub head_loss: Vec<f32>,
    /// Mean over transitions of the mean Q(s, a) of the batch's actions across the heads that
    /// read the transition.
    pub mean_q: f32,
    /// Mean over transitions of the variance of Q(s, a) across the heads that read it.
    pub q_var: f32,
    /// Next states of the batch the target network runs on (`td::next_rows`; each head runs those
    /// its mask keeps).
    pub next_target_rows: usize,
    /// Next states of the batch the online network runs on to pick the next action (each head
    /// runs those its mask keeps).
    pub next_online_rows: usize,
}

/// The network's shape within what the kernels and the checkpoint support.
fn check_shape(cfg: &NetConfig) -> Result<(), NetError> {
    if cfg.heads == 0
        || cfg.heads > 16
        || cfg.hidden == 0
        || cfg.obs_dim == 0
        || cfg.obs_dim > OBS_MAX
        || cfg.n_actions < 2
    {
        return Err(NetError::Config(format!(
            "{cfg:?}: need 1..=16 heads, a hidden width, inputs and >= 2 actions"
        )));
    }
    if !(cfg.prior_scale.is_finite() && cfg.prior_scale >= 0.0) || (cfg.prior_scale > 0.0 && cfg.prior_hidden == 0) {
        return Err(NetError::Config(format!(
            "prior_scale must be finite and >= 0 (with prior_hidden > 0), got {} and {}",
            cfg.prior_scale, cfg.prior_hidden
        )));
    }
    Ok(())
}

/// The shape, and the training settings the shape constrains.
fn check_config(cfg: &NetConfig, train: &TrainConfig) -> Result<(), NetError> {
    check_shape(cfg)?;
    if train.target_mode.uses_allowed() && cfg.n_actions > 16 {
        return Err(NetError::Config(format!(
            "the bounded target keeps next-action masks in 16 bits, but the planner gives {} actions \
             (use target_mode = \"double\" or \"baseline\", or fewer candidates)",
            cfg.n_actions
        )));
    }
    Ok(())
}

/// The ensemble with its target networks and optimizer state, on one backend (`backend`). The
/// native backend runs heads in parallel (rayon), each head's weights (about 0.5 MB at H = 256)
/// staying in its core's cache; only the gradient-norm clip is global.
pub struct Ensemble {
    pub cfg: NetConfig,
    pub train: TrainConfig,
    engine: Engine,
    pub updates: u64,
    /// The last update's optimizer step, when [`step_deferred`](Self::step_deferred) left it for
    /// the next update's passes; nothing reads the weights until [`settle`](Self::settle).
    pending: Option<Adam>,
}

/// The backend an ensemble runs on (the enum keeps the native heads reachable for its tests).
enum Engine {
    Native(native::Native),
    Candle(candle::CandleNet),
}

/// Adam moments smaller than this are zero (see the Adam loop in `native::Head::adam`).
const MOMENT_FLOOR: f32 = 1e-30;

impl Ensemble {
    /// A native ensemble with weights drawn from `seed`; [`on_backend`](Self::on_backend) moves it.
    pub fn new(cfg: NetConfig, train: TrainConfig, seed: u64) -> Result<Ensemble, NetError> {
        check_config(&cfg, &train)?;
        let native = native::Native::init(cfg, Some(seed));
        Ok(Ensemble::with_engine(cfg, train, 0, Engine::Native(native)))
    }

    fn with_engine(cfg: NetConfig, train: TrainConfig, updates: u64, engine: Engine) -> Ensemble {
        Ensemble {
            cfg,
            train,
            engine,
            updates,
            pending: None,
        }
    }

    /// The backend, for reading: the weights it holds are the ensemble's only once no optimizer
    /// step is pending.
    fn backend(&self) -> &dyn backend::Backend {
        assert!(
            self.pending.is_none(),
            "the ensemble's weights were read with an optimizer step pending (call settle first)"
        );
        match &self.engine {
            Engine::Native(n) => n,
            Engine::Candle(c) => c,
        }
    }

    fn backend_mut(&mut self) -> &mut dyn backend::Backend {
        match &mut self.engine {
            Engine::Native(n) => n,
            Engine::Candle(c) => c,
        }
    }

    /// Which backend this ensemble runs on.
    pub fn backend_kind(&self) -> BackendKind {
        match self.engine {
            Engine::Native(_) => BackendKind::Native,
            Engine::Candle(_) => BackendKind::Candle,
        }
    }

    /// The same network (weights, targets, moments, priors, update count) on `kind` at `device`:
    /// a copy of its tensors by name, so nothing changes but where the arithmetic runs. The
    /// native backend runs on the CPU only.
    pub fn on_backend(self, kind: BackendKind, device: DeviceSpec) -> Result<Ensemble, NetError> {
        if kind == BackendKind::Native && device != DeviceSpec::Cpu {
            return Err(NetError::Config(format!(
                "the native backend runs on the CPU; device {device} needs backend = \"candle\""
            )));
        }
        if kind == self.backend_kind() && kind == BackendKind::Native {
            return Ok(self);
        }
        let map = self.tensors()?;
        let engine = match kind {
            BackendKind::Native => Engine::Native(native::Native::from_map(self.cfg, &map, Parts::All)?),
            BackendKind::Candle => Engine::Candle(candle::CandleNet::from_map(self.cfg, &map, device)?),
        };
        Ok(Ensemble::with_engine(self.cfg, self.train, self.updates, engine))
    }

    /// The last update's gradient before the clip, named as the online tensors (the backends'
    /// parity test reads it).
    pub fn gradients(&self) -> Result<std::collections::HashMap<String, candle_core::Tensor>, NetError> {
        self.backend().gradients()
    }

    /// Q-values of every head for a batch of observations (row-major `[n, obs_dim]`): `[E][n][A]`.
    /// On the native backend each row's values are the same bits as [`q`](Self::q) gives for that
    /// row alone.
    pub fn q_batch(&self, obs: &[f32]) -> Result<Vec<Vec<Vec<f32>>>, NetError> {
        let n = self.rows(obs)?;
        let a_n = self.cfg.n_actions;
        Ok(self
            .backend()
            .q_heads(obs, n)?
            .into_iter()
            .map(|q| q.chunks_exact(a_n).map(|r| r.to_vec()).collect())
            .collect())
    }

    /// [`q_batch`](Self::q_batch) arranged by row: `[n][E][A]`, one Q table per observation.
    pub fn q_rows(&self, obs: &[f32]) -> Result<Vec<Vec<Vec<f32>>>, NetError> {
        let by_head = self.q_batch(obs)?;
        let n = by_head.first().map_or(0, |h| h.len());
        Ok((0..n).map(|i| by_head.iter().map(|h| h[i].clone()).collect()).collect())
    }

    /// Q-values of every head at one observation: `q[head][action]`.
    pub fn q(&self, obs: &[f32]) -> Result<Vec<Vec<f32>>, NetError> {
        // A buffer shorter than one row goes to q_batch whole, which refuses it.
        let row = obs.get(..self.cfg.obs_dim).unwrap_or(obs);
        Ok(self.q_batch(row)?.into_iter().map(|mut h| h.remove(0)).collect())
    }

    /// Rows in a row-major observation buffer; its length must be a multiple of obs_dim.
    fn rows(&self, obs: &[f32]) -> Result<usize, NetError> {
        let d0 = self.cfg.obs_dim;
        if obs.is_empty() || !obs.len().is_multiple_of(d0) {
            return Err(NetError::Config(format!(
                "observation buffer of {} numbers is not a whole number of {d0}-number rows",
                obs.len()
            )));
        }
        Ok(obs.len() / d0)
    }

    /// One TD update on `batch`; returns the loss, new priorities and the pre-clip gradient norm.
    pub fn step(&mut self, batch: &TrainBatch) -> Result<StepReport, NetError> {
        let rep = self.step_deferred(batch)?;
        self.settle()?;
        Ok(rep)
    }

    /// [`step`](Self::step), leaving its Adam step (and the Polyak target's) to the next update,
    /// which applies it head by head just before the head's passes read the weights, or to
    /// [`settle`](Self::settle): the same arithmetic in the same order, without a parallel pass of
    /// its own (`deferred_steps_change_no_bit`). Until then nothing may read the weights.
    pub fn step_deferred(&mut self, batch: &TrainBatch) -> Result<StepReport, NetError> {
        let bsz = batch.len();
        self.check_batch(batch)?;
        let pass = Pass {
            cfg: self.cfg,
            mode: self.train.target_mode,
            bounds: self.train.q_bounds,
            discounts: td::discounts(self.train.gamma, &batch.horizons, bsz),
        };
        // The previous update's Adam step if it is pending, forward, TD errors and backward, then
        // the global clip, then this update's Adam and Polyak target (applied by the next update).
        let first = self.pending.take();
        let learned = self.backend_mut().learn(first.as_ref(), &pass, batch)?;
        let norm = learned.sq.sqrt();
        let scale = if norm > self.train.grad_clip {
            (self.train.grad_clip / norm) as f32
        } else {
            1.0
        };
        let adam = Adam::at(&self.train, self.updates + 1, scale);
        self.pending = Some(adam);
        self.updates += 1;
        if adam.tau == 0.0 && self.updates.is_multiple_of(self.train.target_every) {
            self.settle()?;
            self.backend_mut().copy_target()?;
        }
        let tds: Vec<&[f32]> = learned.tds.iter().map(Vec::as_slice).collect();
        let priorities = td::priorities(&tds, &batch.masks);
        let q: Vec<&[f32]> = learned.q_taken.iter().map(Vec::as_slice).collect();
        let (mean_abs_td, mean_q, q_var) = td::read_means(&tds, &q, &batch.masks);
        Ok(StepReport {
            loss: learned.loss.iter().sum(),
            head_loss: learned.loss,
            priorities,
            grad_norm: norm as f32,
            mean_weight: batch.weights.iter().sum::<f32>() / bsz.max(1) as f32,
            mean_abs_td,
            mean_q,
            q_var,
            next_target_rows: learned.next_rows.0,
            next_online_rows: learned.next_rows.1,
        })
    }

    /// Apply the optimizer step [`step_deferred`](Self::step_deferred) left pending, if any: then the
    /// weights are the ones [`step`](Self::step) would have left.
    pub fn settle(&mut self) -> Result<(), NetError> {
        match self.pending.take() {
            Some(adam) => self.backend_mut().apply(&adam),
            None => Ok(()),
        }
    }

    /// The batch's optional columns must have one entry per transition where they are used.
    fn check_batch(&self, batch: &TrainBatch) -> Result<(), NetError> {
        let bsz = batch.len();
        if !batch.horizons.is_empty() && batch.horizons.len() != bsz {
            return Err(NetError::Config(format!(
                "{} horizons for {bsz} transitions",
                batch.horizons.len()
            )));
        }
        if self.train.target_mode.uses_allowed() && batch.next_allowed.len() != bsz {
            return Err(NetError::Config(format!(
                "the {:?} target needs one allowed-action mask per transition, got {} for {bsz}",
                self.train.target_mode,
                batch.next_allowed.len()
            )));
        }
        Ok(())
    }

    /// Gradient of the last step (tests).
    #[cfg(test)]
    fn grad_w(&self, l: usize, e: usize) -> &[f32] {
        &self.native().heads[e].grads.w[l]
    }

    #[cfg(test)]
    fn set_w(&mut self, l: usize, e: usize, k: usize, v: f32) {
        self.native_mut().heads[e].online.w[l][k] = v;
    }

    /// The native heads (tests).
    #[cfg(test)]
    fn native(&self) -> &native::Native {
        match &self.engine {
            Engine::Native(n) => n,
            Engine::Candle(_) => panic!("a native ensemble was expected"),
        }
    }

    #[cfg(test)]
    fn native_mut(&mut self) -> &mut native::Native {
        match &mut self.engine {
            Engine::Native(n) => n,
            Engine::Candle(_) => panic!("a native ensemble was expected"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::kernels::head_forward;
    use super::*;
    use crate::qtable::argmax_allowed;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Checkpoints, weight broadcasts and resumes all load through `from_bytes`: a non-finite value
    /// anywhere is refused, naming the tensor.
    #[test]
    fn a_non_finite_weight_is_refused_by_name() {
        for (bad, name) in [(f32::NAN, "online.fc4.bias"), (f32::INFINITY, "online.fc2.weight")] {
            let mut net = Ensemble::new(cfg(), TrainConfig::default(), 5).unwrap();
            if name.ends_with("bias") {
                net.native_mut().heads[0].online.b[3][1] = bad;
            } else {
                net.native_mut().heads[9].online.w[1][7] = bad;
            }
            let bytes = net.online_to_bytes().unwrap();
            let Err(e) = Ensemble::from_bytes(cfg(), TrainConfig::default(), 0, &bytes, Parts::Online) else {
                panic!("a non-finite {name} was accepted");
            };
            let e = e.to_string();
            assert!(e.contains(name) && e.contains("non-finite"), "{e}");
        }
        let net = Ensemble::new(cfg(), TrainConfig::default(), 5).unwrap();
        let bytes = net.online_to_bytes().unwrap();
        Ensemble::from_bytes(cfg(), TrainConfig::default(), 0, &bytes, Parts::Online).unwrap();
    }

    /// Every tensor's bits, by name in name order (for comparing two ensembles exactly).
    pub(super) fn tensor_bits(m: &std::collections::HashMap<String, candle_core::Tensor>) -> Vec<(String, Vec<u32>)> {
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut v: Vec<_> = m
            .iter()
            .map(|(k, t)| (k.clone(), flat(t).iter().map(|x| x.to_bits()).collect()))
            .collect();
        v.sort();
        v
    }

    pub(super) fn cfg() -> NetConfig {
        NetConfig {
            heads: 10,
            hidden: 64,
            obs_dim: 16,
            n_actions: 8,
            input_affine: identity_input(),
            prior_scale: 0.0,
            prior_hidden: PRIOR_HIDDEN,
        }
    }

    pub(super) fn batch(n: usize, seed: u64) -> TrainBatch {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        TrainBatch {
            states: (0..n * 16).map(|_| rng.gen()).collect(),
            next_states: (0..n * 16).map(|_| rng.gen()).collect(),
            actions: (0..n).map(|_| rng.gen_range(0..8)).collect(),
            rewards: (0..n).map(|_| rng.gen_range(0..2) as f32).collect(),
            dones: (0..n).map(|_| rng.gen_bool(0.3)).collect(),
            next_baseline_actions: (0..n).map(|_| rng.gen_range(0..8)).collect(),
            horizons: Vec::new(),
            masks: (0..n).map(|_| rng.gen::<u16>() & 0x3ff).collect(),
            weights: (0..n).map(|_| rng.gen_range(0.2..1.0)).collect(),
            // Every action allowed: the default (bounded) target then computes Double DQN's.
            next_allowed: vec![0xff; n],
        }
    }

    /// Leaving each Adam step to the next update's passes changes nothing: update by update the
    /// same reports, and once settled the same weights, targets and moments to the bit, with the
    /// Polyak target and with hard copies (which settle first), with the clip idle and active, on
    /// both backends. Reading the weights with a step pending is refused.
    #[test]
    fn deferred_steps_change_no_bit() {
        let bits = tensor_bits;
        let rep_bits = |r: &StepReport| -> Vec<u32> {
            let mut v = vec![
                r.loss.to_bits(),
                r.grad_norm.to_bits(),
                r.mean_q.to_bits(),
                r.q_var.to_bits(),
            ];
            v.extend(r.priorities.iter().map(|p| p.to_bits()));
            v
        };
        let settings = [(0.005, 1000, 10.0), (0.0, 3, 10.0), (0.005, 1000, 1e-3)];
        for kind in [BackendKind::Native, BackendKind::Candle] {
            for (tau, every, clip) in settings {
                let train = TrainConfig {
                    target_tau: tau,
                    target_every: every,
                    grad_clip: clip,
                    ..Default::default()
                };
                let new = || {
                    Ensemble::new(cfg(), train, 3)
                        .unwrap()
                        .on_backend(kind, DeviceSpec::Cpu)
                        .unwrap()
                };
                let (mut now, mut later) = (new(), new());
                for k in 0..7 {
                    let b = batch(48, 40 + k);
                    let (a, d) = (now.step(&b).unwrap(), later.step_deferred(&b).unwrap());
                    assert_eq!(
                        rep_bits(&a),
                        rep_bits(&d),
                        "{kind} τ {tau} every {every} clip {clip}, update {k}"
                    );
                }
                assert!(later.pending.is_some());
                let read = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| later.tensors().map(|_| ())));
                assert!(read.is_err(), "weights were read with a step pending");
                later.settle().unwrap();
                assert_eq!(now.updates, later.updates);
                assert_eq!(
                    bits(&now.tensors().unwrap()),
                    bits(&later.tensors().unwrap()),
                    "{kind} τ {tau} clip {clip}"
                );
            }
        }
    }

    /// The bounded target is the baseline target when only π_rb(s') is allowed, and Double DQN when
    /// every action is: same weights to the bit after several updates (the target network is copied
    /// in between, so the next-state argmax matters).
    #[test]
    fn bounded_target_spans_baseline_and_double() {
        let c = NetConfig {
            hidden: 16,
            heads: 4,
            ..cfg()
        };
        let run = |mode: TargetMode, allowed: &dyn Fn(&TrainBatch, usize) -> u16| {
            let train = TrainConfig {
                target_mode: mode,
                target_every: 2,
                ..Default::default()
            };
            let mut net = Ensemble::new(c, train, 3).unwrap();
            for k in 0..6 {
                let mut b = batch(32, 10 + k);
                b.next_allowed = (0..32).map(|i| allowed(&b, i)).collect();
                net.step(&b).unwrap();
            }
            net.native().heads.iter().map(|h| h.online.clone()).collect::<Vec<_>>()
        };
        let only_rb = |b: &TrainBatch, i: usize| 1u16 << b.next_baseline_actions[i];
        let all = |_: &TrainBatch, _: usize| 0xff;
        let bounded_rb = run(TargetMode::Bounded, &only_rb);
        assert_eq!(bounded_rb, run(TargetMode::Baseline, &only_rb));
        let bounded_all = run(TargetMode::Bounded, &all);
        assert_eq!(bounded_all, run(TargetMode::Double, &all));
        assert_ne!(bounded_rb, bounded_all, "the two ends differ on this data");
        // A missing mask is refused, not read as "everything allowed".
        let mut net = Ensemble::new(
            c,
            TrainConfig {
                target_mode: TargetMode::Bounded,
                ..Default::default()
            },
            3,
        )
        .unwrap();
        let unmasked = TrainBatch {
            next_allowed: Vec::new(),
            ..batch(8, 1)
        };
        assert!(net
            .step(&unmasked)
            .unwrap_err()
            .to_string()
            .contains("allowed-action mask"));
        let wide = NetConfig { n_actions: 22, ..c };
        let e = Ensemble::new(wide, TrainConfig::default(), 3)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("16 bits") && e.contains("22 actions"), "{e}");
        let double = TrainConfig {
            target_mode: TargetMode::Double,
            ..Default::default()
        };
        assert!(Ensemble::new(wide, double, 3).is_ok());
    }

    #[test]
    fn argmax_allowed_respects_the_mask_and_breaks_ties_low() {
        let v = [0.5, 0.9, 0.9, 0.1];
        assert_eq!(argmax_allowed(&v, 0b1111), Some(1));
        assert_eq!(argmax_allowed(&v, 0b1001), Some(0));
        assert_eq!(argmax_allowed(&v, 0b1000), Some(3));
        assert_eq!(argmax_allowed(&v, 0), None);
    }

    /// Lockstep evaluation relies on this: a row's Q-values do not depend on what shares its batch,
    /// and they agree with the training forward pass up to summation order.
    #[test]
    fn batched_inference_equals_one_row_at_a_time() {
        let mut input_affine = identity_input();
        input_affine[2] = [3.0, -1.0];
        let c = NetConfig {
            prior_scale: 0.3,
            input_affine,
            ..cfg()
        };
        let mut net = Ensemble::new(c, TrainConfig::default(), 4).unwrap();
        for i in 0..5 {
            net.step(&batch(64, 10 + i)).unwrap();
        }
        // 37 rows: two full blocks and a partial one; some inputs exactly zero.
        let mut b = batch(37, 3);
        b.states.iter_mut().step_by(5).for_each(|v| *v = 0.0);
        let rows = net.q_rows(&b.states).unwrap();
        assert_eq!(rows.len(), 37);
        let mut scratch: [Vec<f32>; LAYERS] = Default::default();
        let d = dims(&c);
        let pd = dims_h(&c, c.prior_hidden);
        for (i, row) in rows.iter().enumerate() {
            let x = &b.states[i * 16..(i + 1) * 16];
            let alone = net.q(x).unwrap();
            let bits = |q: &Vec<Vec<f32>>| q.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(row), bits(&alone), "row {i}");
            for (e, h) in net.native().heads.iter().enumerate() {
                let mut t = head_forward(&h.online, &d, &c.input_affine, x, 1, &mut scratch);
                let p = head_forward(h.prior.as_ref().unwrap(), &pd, &c.input_affine, x, 1, &mut scratch);
                t.iter_mut().zip(&p).for_each(|(v, p)| *v += c.prior_scale * p);
                for (a, v) in t.iter().enumerate() {
                    assert!(
                        (v - row[e][a]).abs() < 1e-4,
                        "head {e} action {a}: {v} vs {}",
                        row[e][a]
                    );
                }
            }
        }
        assert!(net.q(&b.states[..15]).is_err(), "a short observation is refused");
        assert!(net.q_rows(&b.states[..20]).is_err(), "a ragged buffer is refused");
    }

    #[test]
    fn untrained_heads_disagree() {
        let net = Ensemble::new(NetConfig { hidden: 256, ..cfg() }, TrainConfig::default(), 1).unwrap();
        let b = batch(200, 2);
        let q = net.q_batch(&b.states).unwrap();
        let mut var_sum = 0.0;
        for i in 0..200 {
            for a in 0..8 {
                let vals: Vec<f32> = q.iter().map(|head| head[i][a]).collect();
                let m = vals.iter().sum::<f32>() / 10.0;
                var_sum += vals.iter().map(|v| (v - m).powi(2)).sum::<f32>() / 10.0;
            }
        }
        let mean_var = var_sum / (200.0 * 8.0);
        assert!(mean_var > 0.1, "mean variance across heads {mean_var}");
    }

    /// The hand-written backward pass against central finite differences of the loss.
    #[test]
    fn gradients_match_finite_differences() {
        // With a prior and a non-trivial input map, so both enter the check.
        let mut input_affine = identity_input();
        input_affine[3] = [4.0, -2.0];
        let c = NetConfig {
            heads: 3,
            hidden: 8,
            obs_dim: 16,
            n_actions: 8,
            input_affine,
            prior_scale: 0.5,
            prior_hidden: 4,
        };
        let train = TrainConfig {
            lr: 0.0,
            target_mode: TargetMode::Baseline,
            grad_clip: 1e9,
            ..Default::default()
        };
        let b = batch(5, 3);
        let base = Ensemble::new(c, train, 4).unwrap();
        let loss_with = |l: usize, e: usize, k: usize, delta: f32| -> f64 {
            let mut n = Ensemble::new(c, train, 4).unwrap();
            let w0 = base.native().heads[e].online.w[l][k];
            n.set_w(l, e, k, w0 + delta);
            n.step(&b).unwrap().loss as f64
        };
        let mut n = Ensemble::new(c, train, 4).unwrap();
        n.step(&b).unwrap();
        for (l, e, k) in [(0usize, 0usize, 5usize), (1, 1, 17), (2, 2, 40), (3, 1, 9)] {
            let analytic = n.grad_w(l, e)[k] as f64;
            let h = 1e-2f32;
            let numeric = (loss_with(l, e, k, h) - loss_with(l, e, k, -h)) / (2.0 * h as f64);
            assert!(
                (numeric - analytic).abs() < 1e-4 + 0.02 * analytic.abs(),
                "layer {l} head {e} weight {k}: numeric {numeric} analytic {analytic}"
            );
        }
    }

    /// An n-step record bootstraps with γ^n: the same update as a one-step record under γ' = γ^n.
    #[test]
    fn horizons_discount_the_bootstrap_by_gamma_to_the_n() {
        let c = NetConfig {
            hidden: 16,
            heads: 3,
            ..cfg()
        };
        let step = |gamma: f32, horizons: Vec<u32>| {
            let train = TrainConfig {
                gamma,
                target_mode: TargetMode::Double,
                q_bounds: [-10.0, 10.0],
                ..Default::default()
            };
            let mut net = Ensemble::new(c, train, 7).unwrap();
            let b = TrainBatch {
                horizons,
                ..batch(16, 3)
            };
            let r = net.step(&b).unwrap();
            (net.online_to_bytes().unwrap(), r.priorities)
        };
        let g = 0.9f32;
        assert_eq!(step(g, vec![4; 16]), step(g.powi(4), Vec::new()));
        assert_ne!(
            step(g, vec![4; 16]),
            step(g, Vec::new()),
            "the horizon changes the update"
        );
        assert_eq!(step(g, vec![1; 16]), step(g, Vec::new()), "no horizons means one-step");
        let mut net = Ensemble::new(c, TrainConfig::default(), 7).unwrap();
        let short = TrainBatch {
            horizons: vec![1; 3],
            ..batch(16, 3)
        };
        assert!(net.step(&short).unwrap_err().to_string().contains("horizons"));
    }

    /// Polyak averaging: after each update target ← target + τ·(online − target), exactly.
    #[test]
    fn polyak_target_follows_the_formula() {
        let c = NetConfig {
            hidden: 8,
            heads: 2,
            ..cfg()
        };
        let tau = 0.25;
        let train = TrainConfig {
            target_tau: tau,
            target_every: 1,
            target_mode: TargetMode::Double,
            ..Default::default()
        };
        let mut net = Ensemble::new(c, train, 4).unwrap();
        for k in 0..3 {
            let before: Vec<HeadParams> = net.native().heads.iter().map(|h| h.target.clone()).collect();
            net.step(&batch(8, k)).unwrap();
            for (h, t0) in net.native().heads.iter().zip(&before) {
                for (l, (tw, ow)) in h.target.w.iter().zip(&h.online.w).enumerate() {
                    for (i, (&t, &o)) in tw.iter().zip(ow).enumerate() {
                        let want = t0.w[l][i] + tau as f32 * (o - t0.w[l][i]);
                        assert_eq!(t, want, "layer {l} weight {i} after update {k}");
                    }
                }
                assert_ne!(
                    &h.target, &h.online,
                    "τ < 1 keeps the target behind (target_every ignored)"
                );
            }
        }
    }

    /// Priorities are the masked heads' mean |TD error|: heads erring in opposite directions do
    /// not cancel. Terminal transitions (y = r) make the TD errors Q_e(s, a) − r, known up front.
    #[test]
    fn priorities_are_the_heads_mean_absolute_td_error() {
        let c = NetConfig {
            hidden: 16,
            heads: 4,
            ..cfg()
        };
        let mut net = Ensemble::new(c, TrainConfig::default(), 9).unwrap();
        let mut b = batch(12, 5);
        b.dones = vec![true; 12];
        b.rewards = vec![0.5; 12];
        let rows = net.q_rows(&b.states).unwrap();
        let r = net.step(&b).unwrap();
        for (i, &p) in r.priorities.iter().enumerate() {
            let a = b.actions[i] as usize;
            let masked: Vec<f32> = (0..4)
                .filter(|&e| b.masks[i] >> e & 1 == 1)
                .map(|e| (rows[i][e][a] - 0.5).abs())
                .collect();
            let all: Vec<f32> = (0..4).map(|e| (rows[i][e][a] - 0.5).abs()).collect();
            let use_ = if masked.is_empty() { &all } else { &masked };
            let want = use_.iter().sum::<f32>() / use_.len() as f32 + 1e-6;
            assert!((p - want).abs() < 1e-5, "transition {i}: {p} vs {want}");
        }
        assert!(r.mean_weight > 0.0 && r.mean_abs_td > 0.0);
    }

    #[test]
    fn td_targets_are_clipped_to_the_return_range() {
        // A self-loop paying 1 every step is outside this task's returns; its unclipped value is 200.
        let mut b = batch(64, 9);
        b.next_states = b.states.clone();
        for i in 0..64 {
            b.rewards[i] = 1.0;
            b.dones[i] = false;
            b.masks[i] = 0x3ff;
            b.weights[i] = 1.0;
            b.next_baseline_actions[i] = b.actions[i];
        }
        let run = |q_bounds: [f32; 2]| {
            let train = TrainConfig {
                target_mode: TargetMode::Baseline,
                target_every: 10,
                lr: 2e-3,
                q_bounds,
                ..Default::default()
            };
            let mut net = Ensemble::new(cfg(), train, 8).unwrap();
            for _ in 0..400 {
                net.step(&b).unwrap();
            }
            let q = net.q(&b.states[..16]).unwrap();
            q.iter().map(|h| h[b.actions[0] as usize]).fold(f32::MIN, f32::max)
        };
        let clipped = run([0.0, 1.0]);
        let free = run([f32::MIN, f32::MAX]);
        assert!(clipped < 1.1, "clipped Q {clipped}");
        assert!(free > 1.5, "unclipped Q {free}");
    }

    #[test]
    fn priors_travel_with_checkpoints_and_actor_weights() {
        let c = NetConfig {
            prior_scale: 0.5,
            ..cfg()
        };
        let mut net = Ensemble::new(c, TrainConfig::default(), 9).unwrap();
        let b = batch(64, 3);
        for _ in 0..5 {
            net.step(&b).unwrap();
        }
        let obs = &b.states[..16];
        let dir = std::env::temp_dir().join(format!("ubrl-prior-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("e.safetensors");
        net.save(&p).unwrap();
        assert!(net.tensors().unwrap().contains_key("prior.fc1.weight"));
        let back = Ensemble::load(c, TrainConfig::default(), net.updates, &p).unwrap();
        assert_eq!(back.q(obs).unwrap(), net.q(obs).unwrap());
        let online = Ensemble::from_bytes(
            c,
            TrainConfig::default(),
            0,
            &net.online_to_bytes().unwrap(),
            Parts::Online,
        )
        .unwrap();
        assert_eq!(online.q(obs).unwrap(), net.q(obs).unwrap());
        // The prior is part of Q: the same trained weights without it give other values.
        let bare = Ensemble::load(cfg(), TrainConfig::default(), net.updates, &p).unwrap();
        assert_ne!(bare.q(obs).unwrap(), net.q(obs).unwrap());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn learns_a_fixed_target_and_checkpoints_round_trip() {
        // Terminal transitions with reward 1 for action 2 and 0 otherwise: Q(s, a) -> r.
        let mut net = Ensemble::new(cfg(), TrainConfig::default(), 5).unwrap();
        let mut b = batch(64, 6);
        for i in 0..64 {
            b.dones[i] = true;
            b.rewards[i] = (b.actions[i] == 2) as u8 as f32;
            b.masks[i] = 0x3ff;
            b.weights[i] = 1.0;
        }
        let first = net.step(&b).unwrap().loss;
        let mut last = first;
        for _ in 0..300 {
            last = net.step(&b).unwrap().loss;
        }
        assert!(last < 0.1 * first, "loss {first} -> {last}");
        let dir = std::env::temp_dir().join(format!("ubrl-net-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("ensemble.safetensors");
        net.save(&p).unwrap();
        let back = Ensemble::load(cfg(), TrainConfig::default(), net.updates, &p).unwrap();
        assert_eq!(back.q(&b.states[..16]).unwrap(), net.q(&b.states[..16]).unwrap());
        // Wrong shapes and truncation are refused clearly.
        let e = Ensemble::load(NetConfig { hidden: 32, ..cfg() }, TrainConfig::default(), 0, &p)
            .err()
            .unwrap();
        assert!(e.to_string().contains("has shape"), "{e}");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = Ensemble::load(cfg(), TrainConfig::default(), 0, &p).err().unwrap();
        assert!(e.to_string().contains("not a readable safetensors"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
