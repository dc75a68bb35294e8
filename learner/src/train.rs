//! Single-process training (paper Alg. 1): K simulated actors stepped round-robin with the
//! lattice-guarded exploration rule, a prioritized replay buffer as a library, the ensemble learner,
//! the training-count estimator, and a checkpoint at every stage. With a fixed seed a run is
//! deterministic for any K (actors are stepped in a fixed order on one thread; the ensemble's heads
//! run in parallel but each head's arithmetic is sequential).

use crate::counts::{CountConfig, TrainCounts};
use crate::net::{Ensemble, NetConfig, TrainBatch, TrainConfig};
use crate::ubrl::{explore, ExploreBranch, ExploreParams};
use actor::{episode_seed, Config, Outcome, Scenario};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay::{Batch, BufferConfig, PrioritizedBuffer, Transition};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training config: {0}")]
    Config(String),
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    #[error(transparent)]
    Counts(#[from] crate::counts::CountError),
    #[error(transparent)]
    Buffer(#[from] replay::BufferError),
    #[error("cannot write {path}: {source}")]
    Io { path: String, source: std::io::Error },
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
    /// IS exponent, rising linearly from `beta_start` to 1 over the run.
    pub beta_start: f32,
    /// Probability that a head trains on a transition (Bernoulli bootstrap mask).
    pub bootstrap_p: f64,
    pub heads: usize,
    pub hidden: usize,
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
            bootstrap_p: 0.8,
            heads: 10,
            hidden: 256,
            train: TrainConfig::default(),
            explore: ExploreParams::default(),
            counts: CountConfig::default(),
        }
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.frames == 0 || self.actors == 0 || self.stage_every == 0 || self.batch_size == 0 {
            return bad("frames, actors, stage_every and batch_size must be positive".into());
        }
        if !(self.replay_ratio.is_finite() && self.replay_ratio > 0.0 && self.replay_ratio <= 64.0) {
            return bad(format!("replay_ratio must be in (0, 64], got {}", self.replay_ratio));
        }
        if !(0.0..=1.0).contains(&self.bootstrap_p) || !(0.0..=1.0).contains(&self.beta_start) {
            return bad("bootstrap_p and beta_start must lie in [0, 1]".into());
        }
        if self.heads == 0 || self.heads > replay::HEADS_MAX {
            return bad(format!("heads must be in 1..={}", replay::HEADS_MAX));
        }
        Ok(())
    }

    pub fn net_config(&self, sc: &Config) -> NetConfig {
        NetConfig {
            heads: self.heads,
            hidden: self.hidden,
            obs_dim: sc.obs_dim(),
            n_actions: sc.n_actions(),
        }
    }
}

/// Metadata written next to every stage's tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageMeta {
    pub frames: u64,
    pub updates: u64,
    pub episodes: u64,
    pub wall_time_s: f64,
    pub run: RunConfig,
    pub scenario: Config,
    pub code_version: String,
    pub recent_success_rate: f64,
    pub count_cells: usize,
    pub count_memory_bytes: usize,
}

/// One simulated actor.
struct Worker {
    id: usize,
    ep: actor::Episode,
    episodes: u64,
    head: usize,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
}

/// Progress callback data.
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    pub frames: u64,
    pub updates: u64,
    pub episodes: u64,
    pub recent_success: f64,
    pub rl_share: f64,
}

/// Write `bytes` atomically (the replay service's temp file, fsync, rename).
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    replay::service::write_atomic(path, bytes).map_err(|e| TrainError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })
}

/// Train and write stage checkpoints under `run_dir/stages/<frames>/`.
pub fn train(
    scenario: &Config,
    run: &RunConfig,
    run_dir: &Path,
    mut progress: impl FnMut(&Progress),
) -> Result<Vec<PathBuf>, TrainError> {
    run.validate()?;
    let t0 = Instant::now();
    let sc = Scenario::new(scenario.clone());
    let net_cfg = run.net_config(scenario);
    let mut net = Ensemble::new(net_cfg, run.train, run.seed)?;
    let mut counts = TrainCounts::new(run.counts, net_cfg.obs_dim)?;
    let mut buffer = PrioritizedBuffer::new(BufferConfig {
        capacity: run.capacity,
        alpha: run.alpha,
        eps: 1e-6,
    })?;
    let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0x5eed);
    let mut workers: Vec<Worker> = (0..run.actors)
        .map(|id| {
            let base = run.seed.wrapping_mul(1_000_003).wrapping_add(id as u64);
            let mut wrng = ChaCha8Rng::seed_from_u64(base ^ 0xac70);
            Worker {
                id,
                ep: sc.episode(episode_seed(base, 0)),
                episodes: 0,
                head: wrng.gen_range(0..run.heads),
                rng: wrng,
                obs: Vec::new(),
                next_obs: Vec::new(),
            }
        })
        .collect();
    let mut frames = 0u64;
    let mut episodes = 0u64;
    let mut updates_due = 0.0f64;
    let mut recent: std::collections::VecDeque<bool> = Default::default();
    let (mut rl_steps, mut steps) = (0u64, 0u64);
    let mut batch = Batch::default();
    let mut tb = TrainBatch::default();
    let mut stages = Vec::new();
    let d = net_cfg.obs_dim;
    while frames < run.frames {
        for w in workers.iter_mut() {
            // Act.
            let a_rb = w.ep.baseline_action();
            w.ep.observation(&mut w.obs);
            let q = net.q(&w.obs)?;
            let n_rb = counts.count(&w.obs, a_rb);
            let (a, branch) = explore(&q, w.head, a_rb, n_rb, frames, &run.explore, &mut w.rng);
            rl_steps += (branch != ExploreBranch::Baseline) as u64;
            steps += 1;
            let info = w.ep.step(a).expect("exploration picks valid actions");
            let done = info.outcome.is_some();
            let next_rb = if done { a_rb } else { w.ep.baseline_action() };
            w.ep.observation(&mut w.next_obs);
            let mut t = Transition::from_parts(&w.obs, &w.next_obs);
            t.action = a as u8;
            t.reward = info.reward;
            t.done = done as u8;
            t.next_baseline_action = next_rb as u8;
            t.mask = (0..run.heads)
                .filter(|_| w.rng.gen_bool(run.bootstrap_p))
                .fold(0u16, |m, e| m | 1 << e);
            t.actor_id = w.id as u32;
            t.episode_id = w.episodes;
            t.step = w.ep.steps - 1;
            t.policy_version = net.updates;
            t.seq = frames;
            buffer.insert(&t);
            frames += 1;
            if let Some(o) = info.outcome {
                episodes += 1;
                recent.push_back(o == Outcome::Success);
                if recent.len() > 200 {
                    recent.pop_front();
                }
                w.episodes += 1;
                let base = run.seed.wrapping_mul(1_000_003).wrapping_add(w.id as u64);
                w.ep = sc.episode(episode_seed(base, w.episodes));
                w.head = w.rng.gen_range(0..run.heads);
            }
            // Learn at the configured replay ratio.
            if frames >= run.learning_starts {
                updates_due += run.replay_ratio;
                while updates_due >= 1.0 {
                    updates_due -= 1.0;
                    let beta = run.beta_start + (1.0 - run.beta_start) * (frames as f32 / run.frames as f32).min(1.0);
                    buffer.sample_into(run.batch_size, beta, &mut rng, &mut batch)?;
                    tb.states.clear();
                    tb.next_states.clear();
                    tb.actions.clear();
                    tb.rewards.clear();
                    tb.dones.clear();
                    tb.next_baseline_actions.clear();
                    tb.masks.clear();
                    tb.weights.clear();
                    for (t, &wgt) in batch.items.iter().zip(&batch.weights) {
                        tb.states.extend_from_slice(&t.state[..d]);
                        tb.next_states.extend_from_slice(&t.next_state[..d]);
                        tb.actions.push(t.action);
                        tb.rewards.push(t.reward);
                        tb.dones.push(t.done != 0);
                        tb.next_baseline_actions.push(t.next_baseline_action);
                        tb.masks.push(t.mask);
                        tb.weights.push(wgt);
                        // N_t counts training uses, not storage.
                        counts.record(&t.state[..d], t.action as usize);
                    }
                    let rep = net.step(&tb)?;
                    buffer.update_priorities(&batch.keys, &rep.priorities)?;
                }
            }
            let recent_success = recent.iter().filter(|&&s| s).count() as f64 / recent.len().max(1) as f64;
            if frames.is_multiple_of(1000) {
                progress(&Progress {
                    frames,
                    updates: net.updates,
                    episodes,
                    recent_success,
                    rl_share: rl_steps as f64 / steps.max(1) as f64,
                });
            }
            if frames.is_multiple_of(run.stage_every) || frames == run.frames {
                let dir = run_dir.join("stages").join(format!("{frames:08}"));
                std::fs::create_dir_all(&dir).map_err(|source| TrainError::Io {
                    path: dir.display().to_string(),
                    source,
                })?;
                net.save(&dir.join("ensemble.safetensors"))?;
                write_atomic(&dir.join("counts.bin"), &counts.to_bytes())?;
                let meta = StageMeta {
                    frames,
                    updates: net.updates,
                    episodes,
                    wall_time_s: t0.elapsed().as_secs_f64(),
                    run: run.clone(),
                    scenario: scenario.clone(),
                    code_version: env!("CARGO_PKG_VERSION").to_string(),
                    recent_success_rate: recent_success,
                    count_cells: counts.cells(),
                    count_memory_bytes: counts.memory_bytes(),
                };
                write_atomic(
                    &dir.join("meta.json"),
                    &serde_json::to_vec_pretty(&meta).expect("meta serialises"),
                )?;
                stages.push(dir);
            }
            if frames >= run.frames {
                break;
            }
        }
    }
    Ok(stages)
}

/// A stage checkpoint loaded back: the ensemble, the counts and the metadata.
pub struct Stage {
    pub meta: StageMeta,
    pub net: Ensemble,
    pub counts: TrainCounts,
}

impl Stage {
    pub fn load(dir: &Path) -> Result<Stage, String> {
        let meta_path = dir.join("meta.json");
        let meta: StageMeta = serde_json::from_slice(
            &std::fs::read(&meta_path).map_err(|e| format!("cannot read {}: {e}", meta_path.display()))?,
        )
        .map_err(|e| format!("corrupt {}: {e}", meta_path.display()))?;
        let net_cfg = meta.run.net_config(&meta.scenario);
        let net = Ensemble::load(net_cfg, meta.run.train, meta.updates, &dir.join("ensemble.safetensors"))
            .map_err(|e| e.to_string())?;
        let cpath = dir.join("counts.bin");
        let counts = TrainCounts::from_bytes(
            &std::fs::read(&cpath).map_err(|e| format!("cannot read {}: {e}", cpath.display()))?,
        )
        .map_err(|e| format!("{}: {e}", cpath.display()))?;
        Ok(Stage { meta, net, counts })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::Ubrl;
    use crate::ubrl::UbrlParams;

    fn tiny() -> RunConfig {
        RunConfig {
            frames: 600,
            stage_every: 300,
            learning_starts: 100,
            capacity: 10_000,
            hidden: 16,
            heads: 4,
            actors: 2,
            ..Default::default()
        }
    }

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ubrl-train-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_seeded_run_is_deterministic_and_its_stages_load() {
        let sc = Config::default();
        let (a, b) = (tmp("a"), tmp("b"));
        let sa = train(&sc, &tiny(), &a, |_| {}).unwrap();
        let sb = train(&sc, &tiny(), &b, |_| {}).unwrap();
        assert_eq!(sa.len(), 2);
        for (x, y) in sa.iter().zip(&sb) {
            for f in ["ensemble.safetensors", "counts.bin"] {
                assert_eq!(
                    std::fs::read(x.join(f)).unwrap(),
                    std::fs::read(y.join(f)).unwrap(),
                    "{f} differs"
                );
            }
        }
        let stage = Stage::load(&sa[1]).unwrap();
        assert_eq!(stage.meta.frames, 600);
        assert_eq!(stage.meta.updates, 250, "replay ratio 0.5 after 100 frames");
        assert!(stage.counts.total() == 250 * 64, "every trained sample is counted");

        // p_thres = 1 makes UBRL the baseline, decision for decision.
        let scn = Scenario::new(sc.clone());
        for i in 0..4 {
            let s = episode_seed(77, i);
            let mut u = Ubrl::new(
                &stage.net,
                &stage.counts,
                UbrlParams {
                    p_thres: 1.0,
                    n_thres: 0,
                },
            );
            let ru = actor::run_episode(&scn, s, &mut u);
            let rb = actor::run_episode(&scn, s, &mut actor::Baseline);
            assert_eq!(ru, rb);
            assert_eq!(u.rl_decisions, 0);
        }

        // A truncated tensor file or a missing meta is reported, not half-loaded.
        let f = sa[0].join("ensemble.safetensors");
        let bytes = std::fs::read(&f).unwrap();
        std::fs::write(&f, &bytes[..100]).unwrap();
        let e = Stage::load(&sa[0]).err().unwrap();
        assert!(e.contains("not a readable safetensors"), "{e}");
        std::fs::remove_file(sb[0].join("meta.json")).unwrap();
        assert!(Stage::load(&sb[0]).err().unwrap().contains("cannot read"));
        std::fs::remove_dir_all(a).unwrap();
        std::fs::remove_dir_all(b).unwrap();
    }

    #[test]
    fn bad_run_configs_are_refused() {
        let mut c = tiny();
        c.replay_ratio = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("replay_ratio"));
        let mut c = tiny();
        c.heads = 17;
        assert!(c.validate().is_err());
        assert!(toml::from_str::<RunConfig>("frames = 10\nwobble = 1")
            .unwrap_err()
            .to_string()
            .contains("wobble"));
    }
}
