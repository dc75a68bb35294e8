//! The run's configuration (`RunConfig`: budget, learner, replay, exploration, counts, stages) and
//! what derives from it alone: the network's shape for a scenario, β at a frame count, and the
//! updates due after a frame count (the one rule every stage is written by).

use crate::counts::CountConfig;
use crate::net::{BackendKind, DeviceSpec, NetConfig, TrainConfig};
use crate::ubrl::ExploreParams;
use serde::{Deserialize, Serialize};
use sim::Config;

/// A `RunConfig` outside its ranges, with the reason.
#[derive(Debug, thiserror::Error)]
#[error("invalid training config: {0}")]
pub struct RunConfigError(pub String);

/// A prior scale that keeps heads apart away from the data (`prior_tests`). Off by default: at 40k
/// frames (dt 0.5, 300 paired seeds) UBRL reached 26% with it and physical inputs, against 23%
/// with physical inputs alone and 48–60% with neither (README, "Learning status").
pub const PRIOR_SCALE: f32 = 0.3;

/// How observations are scaled before the network's first layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetInput {
    Box,
    Physical,
}

impl NetInput {
    fn legacy() -> NetInput {
        NetInput::Box
    }
}

/// Everything a training run needs besides the scenario config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Collected frames (decisions) to train for (the paper: 300,000).
    pub frames: u64,
    /// Simulated actors stepped round-robin.
    pub actors: usize,
    pub seed: u64,
    /// A stage checkpoint every this many frames.
    pub stage_every: u64,
    pub batch_size: usize,
    /// Updates per collected frame (the authors: 10 updates every 20 frames = 0.5).
    pub replay_ratio: f64,
    /// Frames collected before the first update.
    pub learning_starts: u64,
    pub capacity: usize,
    pub alpha: f64,
    /// IS exponent, rising linearly from `beta_start` to 1 over `beta_frames` frames.
    pub beta_start: f32,
    /// Frames over which β rises to 1 (the paper's budget by default), independent of `frames`, so a
    /// short diagnostic run sees the same weights as the first part of a long one.
    pub beta_frames: u64,
    /// n-step returns: each stored record spans up to this many decisions (1 = one-step TD).
    pub n_step: u32,
    /// The learner's arithmetic: `native` (hand-written CPU kernels, the default) or `candle`
    /// (candle-nn layers and autograd). Either reads and writes the same checkpoints, so a run may
    /// resume on the other.
    pub backend: BackendKind,
    /// Where the candle backend runs: `cpu` or `cuda:N` (a `--features learner/cuda` build).
    pub device: DeviceSpec,
    /// A time limit ends an episode without making it terminal: its records bootstrap from the last
    /// state (the observation holds no clock, so a terminal timeout is a value the state cannot tell).
    pub bootstrap_timeouts: bool,
    /// Diagnostic, not the default (0 = off): every actor cycles the first k evaluation episodes
    /// `Scenario::episode_key(seed, 0..k)`, which `eval ... --episodes k --seed <seed>` evaluates
    /// exactly (in the case world, the first k cases of the evaluation order).
    pub repeat_cases: u64,
    /// Probability that a head trains on a transition (Bernoulli bootstrap mask).
    pub bootstrap_p: f64,
    pub heads: usize,
    pub hidden: usize,
    /// What the network sees: `box` (the [0, 1] observation as is, the default) or `physical`
    /// (positions in tens of metres, speeds in 5 m/s, see `sim::obs::input_affine`; measured worse,
    /// see README "Learning status"). An absent field means `box`, what older checkpoints used.
    #[serde(default = "NetInput::legacy")]
    pub net_input: NetInput,
    /// Scale of each head's fixed random prior network (`net::NetConfig::prior_scale`); absent in
    /// checkpoints written before priors existed, which had none.
    #[serde(default)]
    pub prior_scale: f32,
    pub train: TrainConfig,
    pub explore: ExploreParams,
    pub counts: CountConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            frames: 300_000,
            actors: 1,
            seed: 0,
            stage_every: 20_000,
            batch_size: 64,
            replay_ratio: 0.5,
            learning_starts: 2_000,
            capacity: 1_000_000,
            alpha: 0.9,
            beta_start: 0.1,
            beta_frames: 300_000,
            n_step: 10,
            backend: BackendKind::Native,
            device: DeviceSpec::Cpu,
            bootstrap_timeouts: true,
            repeat_cases: 0,
            bootstrap_p: 0.8,
            heads: 10,
            hidden: 256,
            net_input: NetInput::Box,
            prior_scale: 0.0,
            train: TrainConfig::default(),
            explore: ExploreParams::default(),
            counts: CountConfig::default(),
        }
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), RunConfigError> {
        let bad = |m: String| Err(RunConfigError(m));
        if self.frames == 0 || self.actors == 0 || self.stage_every == 0 || self.batch_size == 0 {
            return bad("frames, actors, stage_every and batch_size must be positive".into());
        }
        if !(self.replay_ratio.is_finite() && self.replay_ratio > 0.0 && self.replay_ratio <= 64.0) {
            return bad(format!("replay_ratio must be in (0, 64], got {}", self.replay_ratio));
        }
        if !(0.0..=1.0).contains(&self.bootstrap_p) || !(0.0..=1.0).contains(&self.beta_start) {
            return bad("bootstrap_p and beta_start must lie in [0, 1]".into());
        }
        if self.heads == 0 || self.heads > replay_core::HEADS_MAX {
            return bad(format!("heads must be in 1..={}", replay_core::HEADS_MAX));
        }
        if self.beta_frames == 0 {
            return bad("beta_frames must be positive".into());
        }
        if !(1..=crate::nstep::N_MAX).contains(&self.n_step) {
            return bad(format!(
                "n_step must be in 1..={} decisions, got {}",
                crate::nstep::N_MAX,
                self.n_step
            ));
        }
        if self.backend == BackendKind::Native && self.device != DeviceSpec::Cpu {
            return bad(format!(
                "device = \"{}\" needs backend = \"candle\" (the native backend runs on the CPU)",
                self.device
            ));
        }
        let t = &self.train;
        if !(t.target_tau.is_finite() && (0.0..=1.0).contains(&t.target_tau)) {
            return bad(format!("train.target_tau must lie in [0, 1], got {}", t.target_tau));
        }
        if t.target_every == 0 {
            return bad("train.target_every must be positive".into());
        }
        if !(t.gamma.is_finite() && t.gamma > 0.0 && t.gamma <= 1.0) {
            return bad(format!("train.gamma must lie in (0, 1], got {}", t.gamma));
        }
        if !(t.adam_eps.is_finite() && t.adam_eps > 0.0 && t.adam_eps <= 1.0) {
            return bad(format!("train.adam_eps must lie in (0, 1], got {}", t.adam_eps));
        }
        if !(t.lr.is_finite() && t.lr > 0.0 && t.lr <= 1.0) {
            return bad(format!("train.lr must lie in (0, 1], got {}", t.lr));
        }
        if !(1..=1000).contains(&self.explore.hold) {
            return bad(format!(
                "explore.hold must be in 1..=1000 decisions, got {}",
                self.explore.hold
            ));
        }
        Ok(())
    }

    /// Whether `other` is the same training run: every setting but where the arithmetic runs
    /// (`backend`, `device`), which changes no checkpoint, so a run written on one resumes on another.
    pub fn same_run_as(&self, other: &RunConfig) -> bool {
        let placed = |r: &RunConfig| RunConfig {
            backend: BackendKind::Native,
            device: DeviceSpec::Cpu,
            ..r.clone()
        };
        placed(self) == placed(other)
    }

    pub fn net_config(&self, sc: &Config) -> NetConfig {
        let mut input_affine = crate::net::identity_input();
        if self.net_input == NetInput::Physical {
            for (slot, m) in input_affine.iter_mut().zip(sim::obs::input_affine(sc)) {
                *slot = m;
            }
        }
        NetConfig {
            heads: self.heads,
            hidden: self.hidden,
            obs_dim: sc.obs_dim(),
            n_actions: sc.n_actions(),
            input_affine,
            prior_scale: self.prior_scale,
            prior_hidden: crate::net::PRIOR_HIDDEN,
        }
    }
}

/// β at `frames` of a run: linear from `beta_start` to 1 over `beta_frames`.
pub fn beta_at(run: &RunConfig, frames: u64) -> f32 {
    run.beta_start + (1.0 - run.beta_start) * (frames as f32 / run.beta_frames as f32).min(1.0)
}

/// Updates due once `frames` have been collected.
pub fn updates_due(run: &RunConfig, frames: u64) -> u64 {
    if frames < run.learning_starts {
        0
    } else {
        ((frames - run.learning_starts + 1) as f64 * run.replay_ratio).floor() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stages and run files written before the thresholds were renamed still load.
    #[test]
    fn the_thresholds_older_names_still_load() {
        let old: RunConfig = toml::from_str("[explore]\nn_thres = 12\n[train]\nbound_n_thres = 7\n").unwrap();
        assert_eq!((old.explore.gate_n_thres, old.train.target_n_thres), (12, 7));
        let new: RunConfig = toml::from_str("[explore]\ngate_n_thres = 12\n[train]\ntarget_n_thres = 7\n").unwrap();
        assert_eq!(old, new);
    }

    /// The backend is a setting beside `n_step`, checked at load; it does not make another run.
    #[test]
    fn the_backend_and_device_parse_validate_and_leave_the_run_the_same() {
        let r: RunConfig = toml::from_str("n_step = 3\nbackend = \"candle\"\ndevice = \"cuda:0\"\n").unwrap();
        assert_eq!((r.backend, r.device), (BackendKind::Candle, DeviceSpec::Cuda(0)));
        r.validate().unwrap();
        assert!(r.same_run_as(&RunConfig {
            n_step: 3,
            ..RunConfig::default()
        }));
        assert!(!r.same_run_as(&RunConfig::default()), "n_step differs");
        let native_gpu = RunConfig {
            device: DeviceSpec::Cuda(0),
            ..RunConfig::default()
        };
        let e = native_gpu.validate().unwrap_err().to_string();
        assert!(e.contains("needs backend = \"candle\""), "{e}");
        for bad in ["backend = \"torch\"", "device = \"gpu\"", "device = \"cuda:x\""] {
            let e = toml::from_str::<RunConfig>(bad).unwrap_err().to_string();
            assert!(e.contains("unknown") || e.contains("variant"), "{bad}: {e}");
        }
        // Older run files have neither field: native on the CPU.
        let old: RunConfig = toml::from_str("n_step = 3\n").unwrap();
        assert_eq!((old.backend, old.device), (BackendKind::Native, DeviceSpec::Cpu));
    }
}
