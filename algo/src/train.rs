//! Single-process training (paper Alg. 1): K simulated actors stepped round-robin with the
//! lattice-guarded exploration rule, a prioritized replay buffer as a library, the ensemble learner,
//! the training-count estimator, and a checkpoint at every stage. With a fixed seed a run is
//! deterministic for any K (actors are stepped in a fixed order on one thread; the ensemble's heads
//! run in parallel but each head's arithmetic is sequential).

use crate::config::{beta_at, updates_due, RunConfig};
use crate::counts::{CountWhat, KeySet, TrainCounts};
use crate::curves::{LearnerTb, RunPoint};
use crate::net::{Ensemble, StepReport};
use crate::rollout::{ModelRef, Worker, WorkerState};
use crate::stage::{stage_dir, stage_dirs, Stage, StageMeta};
use crate::td::TrainBatch;
use crate::ubrl::ExploreBranch;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use replay_core::{Batch, BufferConfig, PrioritizedBuffer, Transition};
use serde::{Deserialize, Serialize};
use sim::{Config, Outcome, Scenario};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid training config: {0}")]
    Config(String),
    #[error(transparent)]
    RunConfig(#[from] crate::config::RunConfigError),
    #[error(transparent)]
    Stage(#[from] crate::stage::StageError),
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    #[error(transparent)]
    Counts(#[from] crate::counts::CountError),
    #[error(transparent)]
    Buffer(#[from] replay_core::BufferError),
    #[error("cannot resume: {0}")]
    Resume(String),
    #[error("tensorboard curve: {0}")]
    Tb(#[from] tfevents::TfEventsError),
    #[error("cannot write {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(transparent)]
    File(#[from] files::FileError),
}

/// Progress callback data.
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    pub frames: u64,
    pub updates: u64,
    pub episodes: u64,
    pub recent_success: f64,
    pub rl_share: f64,
    /// Means over the updates since the previous report.
    pub diag: DiagMeans,
}

/// Means of the learner's step reports over a window of updates (the training curve).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagMeans {
    pub updates: u64,
    pub loss: f64,
    pub grad_norm: f64,
    pub mean_weight: f64,
    pub mean_abs_td: f64,
}

/// Running sums behind [`DiagMeans`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Diag {
    n: u64,
    loss: f64,
    grad_norm: f64,
    mean_weight: f64,
    mean_abs_td: f64,
}

impl Diag {
    pub fn add(&mut self, r: &StepReport) {
        self.n += 1;
        self.loss += r.loss as f64;
        self.grad_norm += r.grad_norm as f64;
        self.mean_weight += r.mean_weight as f64;
        self.mean_abs_td += r.mean_abs_td as f64;
    }

    /// The window's means; the window starts anew.
    pub fn take(&mut self) -> DiagMeans {
        let k = self.n.max(1) as f64;
        let m = DiagMeans {
            updates: self.n,
            loss: self.loss / k,
            grad_norm: self.grad_norm / k,
            mean_weight: self.mean_weight / k,
            mean_abs_td: self.mean_abs_td / k,
        };
        *self = Diag::default();
        m
    }
}

/// The training curve, one row per 1,000 frames: `train_log.csv` in the run folder.
pub const TRAIN_LOG: &str = "train_log.csv";
const TRAIN_LOG_HEADER: &str =
    "frames,updates,episodes,recent_success,rl_share,beta,loss,grad_norm,mean_is_weight,mean_abs_td\n";

fn log_row(p: &Progress, beta: f32) -> String {
    let d = &p.diag;
    format!(
        "{},{},{},{:.4},{:.4},{:.4},{:.6e},{:.6e},{:.6e},{:.6e}\n",
        p.frames,
        p.updates,
        p.episodes,
        p.recent_success,
        p.rl_share,
        beta,
        d.loss,
        d.grad_norm,
        d.mean_weight,
        d.mean_abs_td
    )
}

/// The learning half of Alg. 1, shared by the single-process trainer and the `learner` process:
/// one update from a prioritized batch, counting every sampled pair as trained.
pub struct Learner {
    pub net: Ensemble,
    pub counts: TrainCounts,
    /// `count = "samples"`: the replay keys already counted.
    pub counted: KeySet,
    /// Sampled keys too large to be replay keys, not counted (a corrupt reply).
    pub refused_keys: u64,
    tb: TrainBatch,
    /// N_t(s', ·) of one transition (the bounded target's scratch).
    next_counts: Vec<u32>,
}

impl Learner {
    /// The learner a stage holds (to continue training).
    pub fn from_stage(stage: Stage) -> Learner {
        let mut l = Learner::new(stage.net, stage.counts);
        l.counted = stage.counted;
        l
    }

    /// This learner with its ensemble moved to the run's backend and device (a copy of its
    /// tensors: nothing else changes).
    pub fn placed(mut self, run: &RunConfig) -> Result<Learner, TrainError> {
        self.net = self.net.on_backend(run.backend, run.device)?;
        if run.backend != crate::net::BackendKind::Native {
            tracing::info!("learner backend: {} on {}", run.backend, run.device);
        }
        Ok(self)
    }

    /// The metadata of this learner as the stage at `frames`.
    pub fn stage_meta(
        &self,
        frames: u64,
        episodes: u64,
        wall_time_s: f64,
        recent_success_rate: f64,
        run: &RunConfig,
        scenario: &Config,
    ) -> StageMeta {
        StageMeta {
            frames,
            updates: self.net.updates,
            episodes,
            wall_time_s,
            run: run.clone(),
            scenario: scenario.clone(),
            code_version: env!("CARGO_PKG_VERSION").to_string(),
            recent_success_rate,
            count_cells: self.counts.cells(),
            count_memory_bytes: self.counts.memory_bytes(),
            update_shortfall: updates_due(run, frames).saturating_sub(self.net.updates),
        }
    }

    /// Write this learner as the stage `meta` describes, into `dir`.
    pub fn write_stage(&self, dir: &Path, meta: &StageMeta) -> Result<(), TrainError> {
        Ok(crate::stage::write_stage(
            dir,
            &self.net,
            &self.counts,
            &self.counted,
            meta,
        )?)
    }
}

impl Learner {
    pub fn new(net: Ensemble, counts: TrainCounts) -> Learner {
        Learner {
            net,
            counts,
            counted: KeySet::default(),
            refused_keys: 0,
            tb: TrainBatch::default(),
            next_counts: Vec::new(),
        }
    }

    /// Train on `items` (replay keys `keys`) with importance weights `weights`; returns the step's
    /// report (new priorities, loss, gradient norm, mean weight).
    pub fn update(&mut self, items: &[Transition], keys: &[u64], weights: &[f32]) -> Result<StepReport, TrainError> {
        let rep = self.update_deferred(items, keys, weights)?;
        self.net.settle()?;
        Ok(rep)
    }

    /// [`update`](Self::update) with the optimizer step left to the next update
    /// ([`Ensemble::step_deferred`]): a learner that trains update after update calls
    /// `net.settle()` only before it reads the weights (to publish or to write a stage).
    pub fn update_deferred(
        &mut self,
        items: &[Transition],
        keys: &[u64],
        weights: &[f32],
    ) -> Result<StepReport, TrainError> {
        if keys.len() != items.len() || weights.len() != items.len() {
            return Err(TrainError::Config(format!(
                "a batch of {} transitions with {} keys and {} weights",
                items.len(),
                keys.len(),
                weights.len()
            )));
        }
        let d = self.net.cfg.obs_dim;
        let bound = self
            .net
            .train
            .target_mode
            .uses_allowed()
            .then_some((&self.counts, self.net.train.target_n_thres));
        self.tb
            .fill(items, weights, d, self.net.cfg.n_actions, bound, &mut self.next_counts)
            .map_err(TrainError::Config)?;
        let rep = self.net.step_deferred(&self.tb)?;
        // N_t counts training uses, or stored samples the first time they are trained (counted once
        // the update has succeeded).
        let samples = self.counts.config().count == CountWhat::Samples;
        for (t, &k) in items.iter().zip(keys) {
            let new = if samples {
                self.counted.insert(k).unwrap_or_else(|_| {
                    self.refused_keys += 1;
                    false
                })
            } else {
                true
            };
            if new {
                self.counts.record(&t.state[..d], t.action as usize);
            }
        }
        Ok(rep)
    }
}

/// What a single-process run needs beyond the stage to continue bit for bit.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct ResumeState {
    frames: u64,
    episodes: u64,
    updates_done: u64,
    sampler_word_pos: [u64; 2],
    workers: Vec<WorkerState>,
    recent: Vec<bool>,
    rl_steps: u64,
    steps: u64,
}

const RESUME_FILE: &str = "resume.json";
const BUFFER_FILE: &str = "replay.bin";

/// How a single-process run starts and ends.
#[derive(Clone, Copy, Debug, Default)]
pub struct TrainOptions {
    /// Continue from the run's latest stage (it must have been written by single-process training).
    pub resume: bool,
    /// Stop after the stage at this many frames (the budget still sets the schedules).
    pub stop_at: Option<u64>,
    /// A TensorBoard point every this many updates (`runs/NAME/tb/learner`); 0 = none.
    pub tb_every: u64,
}

/// Train a run from scratch (or resume it) until its frame budget or `opts.stop_at`. Returns the
/// stages written.
pub fn train(
    scenario: &Config,
    run: &RunConfig,
    run_dir: &Path,
    opts: TrainOptions,
    mut progress: impl FnMut(&Progress),
) -> Result<Vec<PathBuf>, TrainError> {
    run.validate()?;
    let t0 = Instant::now();
    let sc = Scenario::new(scenario.clone());
    let mut st = Single::start(&sc, run, run_dir, opts.resume)?;
    let mut batch = Batch::default();
    let mut diag = Diag::default();
    let mut log = open_log(run_dir, st.frames)?;
    let mut tb = LearnerTb::create(run_dir, opts.tb_every, st.learner.net.updates)?;
    let mut stages = Vec::new();
    let mut prev_stage: Option<PathBuf> = stage_dirs(run_dir).last().cloned();
    while st.frames < run.frames {
        st.collect(&sc, run)?;
        // Learn at the configured replay ratio.
        while st.updates_done < updates_due(run, st.frames) {
            st.learn(run, &mut batch, &mut diag, tb.as_mut())?;
        }
        if st.frames.is_multiple_of(1000) {
            let p = st.progress(diag.take());
            std::io::Write::write_all(&mut log, log_row(&p, beta_at(run, st.frames)).as_bytes()).map_err(|source| {
                TrainError::Io {
                    path: run_dir.join(TRAIN_LOG).display().to_string(),
                    source,
                }
            })?;
            progress(&p);
        }
        if st.frames.is_multiple_of(run.stage_every) || st.frames == run.frames {
            let dir = st.write_stage(run_dir, run, scenario, t0.elapsed().as_secs_f64())?;
            // Only the latest stage keeps the (large) buffer: resuming needs no older one.
            if let Some(p) = prev_stage.replace(dir.clone()) {
                let _ = std::fs::remove_file(p.join(BUFFER_FILE));
            }
            stages.push(dir);
            if opts.stop_at.is_some_and(|s| st.frames >= s) {
                break;
            }
        }
    }
    Ok(stages)
}

/// Everything a single-process run holds between frames (what a stage's resume state restores).
struct Single {
    learner: Learner,
    buffer: PrioritizedBuffer,
    workers: Vec<Worker>,
    /// The sampler's random stream.
    rng: ChaCha8Rng,
    frames: u64,
    episodes: u64,
    updates_done: u64,
    /// Outcomes of the last 200 episodes (true = success).
    recent: VecDeque<bool>,
    rl_steps: u64,
    steps: u64,
    /// Sequence number of the next transition inserted.
    seq: u64,
    wall_before: f64,
}

impl Single {
    /// A fresh run, or the run's latest stage when `resume` (refusing stages that exist otherwise).
    fn start(sc: &Scenario, run: &RunConfig, run_dir: &Path, resume: bool) -> Result<Single, TrainError> {
        let rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0x5eed);
        match (resume, stage_dirs(run_dir).last()) {
            (false, Some(last)) => Err(TrainError::Config(format!(
                "{} already holds stages (latest {}); resume it or choose another run name",
                run_dir.display(),
                last.display()
            ))),
            (true, Some(last)) => Single::resume(sc, run, last, rng),
            (_, None) => {
                let net_cfg = run.net_config(&sc.cfg);
                let buffer = PrioritizedBuffer::new(BufferConfig {
                    capacity: run.capacity,
                    alpha: run.alpha,
                    eps: 1e-6,
                })?;
                Ok(Single {
                    learner: Learner::new(
                        Ensemble::new(net_cfg, run.train, run.seed)?,
                        TrainCounts::new(run.counts, net_cfg.obs_dim)?,
                    )
                    .placed(run)?,
                    seq: buffer.counters().inserted,
                    buffer,
                    workers: (0..run.actors as u32)
                        .map(|id| Worker::new(sc, run.seed, id, run))
                        .collect(),
                    rng,
                    frames: 0,
                    episodes: 0,
                    updates_done: 0,
                    recent: VecDeque::new(),
                    rl_steps: 0,
                    steps: 0,
                    wall_before: 0.0,
                })
            }
        }
    }

    fn resume(sc: &Scenario, run: &RunConfig, last: &Path, mut rng: ChaCha8Rng) -> Result<Single, TrainError> {
        let stage = Stage::load(last).map_err(TrainError::Resume)?;
        if !stage.meta.run.same_run_as(run) || stage.meta.scenario != *sc.cfg {
            return Err(TrainError::Resume(format!(
                "{} was trained with a different config; resume with the config it records",
                last.display()
            )));
        }
        let rs: ResumeState = serde_json::from_slice(&read(&last.join(RESUME_FILE))?)
            .map_err(|e| TrainError::Resume(format!("{}: {e}", last.join(RESUME_FILE).display())))?;
        let buffer = PrioritizedBuffer::decode(&read(&last.join(BUFFER_FILE))?)?;
        rng.set_word_pos(((rs.sampler_word_pos[0] as u128) << 64) | rs.sampler_word_pos[1] as u128);
        let workers = rs
            .workers
            .iter()
            .map(|w| Worker::restore(sc, run.seed, run, w))
            .collect::<Result<Vec<_>, _>>()
            .map_err(TrainError::Resume)?;
        tracing::info!("resuming from {} at {} frames", last.display(), rs.frames);
        Ok(Single {
            wall_before: stage.meta.wall_time_s,
            learner: Learner::from_stage(stage).placed(run)?,
            seq: buffer.counters().inserted,
            buffer,
            workers,
            rng,
            frames: rs.frames,
            episodes: rs.episodes,
            updates_done: rs.updates_done,
            recent: rs.recent.into_iter().collect(),
            rl_steps: rs.rl_steps,
            steps: rs.steps,
        })
    }

    /// One frame: worker `frames mod K` decides and steps (round-robin, so a resumed run continues
    /// in turn), and its transitions go into the buffer.
    fn collect(&mut self, sc: &Scenario, run: &RunConfig) -> Result<(), TrainError> {
        let w = &mut self.workers[(self.frames % run.actors as u64) as usize];
        let view = ModelRef {
            net: &self.learner.net,
            counts: &self.learner.counts,
            version: self.learner.net.updates,
        };
        let out = w.step(sc, Some(view), self.frames, &run.explore)?;
        self.rl_steps += (out.branch != ExploreBranch::Baseline) as u64;
        self.steps += 1;
        for mut t in out.transitions {
            t.seq = self.seq;
            self.seq += 1;
            self.buffer.insert(&t);
        }
        self.frames += 1;
        if let Some(o) = out.outcome {
            self.episodes += 1;
            self.recent.push_back(o == Outcome::Success);
            if self.recent.len() > 200 {
                self.recent.pop_front();
            }
        }
        Ok(())
    }

    /// One prioritized update (and a TensorBoard point when one is due).
    fn learn(
        &mut self,
        run: &RunConfig,
        batch: &mut Batch,
        diag: &mut Diag,
        tb: Option<&mut LearnerTb>,
    ) -> Result<(), TrainError> {
        let beta = beta_at(run, self.frames);
        self.buffer.sample_into(run.batch_size, beta, &mut self.rng, batch)?;
        let rep = self.learner.update(&batch.items, &batch.keys, &batch.weights)?;
        self.buffer.update_priorities(&batch.keys, &rep.priorities)?;
        diag.add(&rep);
        self.updates_done += 1;
        if let Some(tb) = tb {
            if tb.add(&rep, self.learner.net.updates) {
                let c = self.buffer.counters();
                tb.write(&RunPoint {
                    frames: self.frames,
                    updates: self.learner.net.updates,
                    beta,
                    replay_size: self.buffer.len() as u64,
                    samples_per_insert: c.sampled as f64 / c.inserted.max(1) as f64,
                    count_cells: self.learner.counts.cells(),
                    ..Default::default()
                })?;
            }
        }
        Ok(())
    }

    fn recent_success(&self) -> f64 {
        self.recent.iter().filter(|&&s| s).count() as f64 / self.recent.len().max(1) as f64
    }

    fn progress(&self, diag: DiagMeans) -> Progress {
        Progress {
            frames: self.frames,
            updates: self.learner.net.updates,
            episodes: self.episodes,
            recent_success: self.recent_success(),
            rl_share: self.rl_steps as f64 / self.steps.max(1) as f64,
            diag,
        }
    }

    /// The stage at the current frame count: buffer and resume state first, then the learner's
    /// files, `meta.json` last (it marks the stage whole).
    fn write_stage(
        &self,
        run_dir: &Path,
        run: &RunConfig,
        scenario: &Config,
        wall_s: f64,
    ) -> Result<PathBuf, TrainError> {
        let dir = stage_dir(run_dir, self.frames);
        std::fs::create_dir_all(&dir).map_err(|source| TrainError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        let pos = self.rng.get_word_pos();
        let rs = ResumeState {
            frames: self.frames,
            episodes: self.episodes,
            updates_done: self.updates_done,
            sampler_word_pos: [(pos >> 64) as u64, pos as u64],
            workers: self.workers.iter().map(Worker::state).collect(),
            recent: self.recent.iter().copied().collect(),
            rl_steps: self.rl_steps,
            steps: self.steps,
        };
        files::write_atomic(&dir.join(BUFFER_FILE), &self.buffer.encode())?;
        files::write_atomic(
            &dir.join(RESUME_FILE),
            &serde_json::to_vec(&rs).expect("resume state serialises"),
        )?;
        let meta = self.learner.stage_meta(
            self.frames,
            self.episodes,
            self.wall_before + wall_s,
            self.recent_success(),
            run,
            scenario,
        );
        self.learner.write_stage(&dir, &meta)?;
        Ok(dir)
    }
}

/// The run's training curve for appending: rows past `frames` (from a run that died after its
/// last stage) are dropped, so a resumed run's curve has each frame count once.
fn open_log(run_dir: &Path, frames: u64) -> Result<std::fs::File, TrainError> {
    let path = run_dir.join(TRAIN_LOG);
    let io = |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    };
    std::fs::create_dir_all(run_dir).map_err(io)?;
    let old = std::fs::read_to_string(&path).unwrap_or_default();
    let kept: String = old
        .lines()
        .skip(1)
        .filter(|l| {
            l.split(',')
                .next()
                .and_then(|f| f.parse::<u64>().ok())
                .is_some_and(|f| f <= frames)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&path, format!("{TRAIN_LOG_HEADER}{kept}")).map_err(io)?;
    std::fs::OpenOptions::new().append(true).open(&path).map_err(io)
}

fn read(p: &Path) -> Result<Vec<u8>, TrainError> {
    std::fs::read(p).map_err(|e| TrainError::Resume(format!("cannot read {}: {e}", p.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::counts::CountConfig;
    use crate::net::{NetConfig, TrainConfig};
    use crate::policy::Ubrl;
    use crate::stage::COUNTED_FILE;
    use crate::ubrl::UbrlParams;

    /// The bounded target's masks come from the learner's own count table: with nothing counted at
    /// s' only π_rb(s') is allowed, so the first update is the baseline target's to the bit; once
    /// (s', a) pairs are trained often enough, they join.
    #[test]
    fn bounded_masks_follow_the_count_table() {
        use crate::td::TargetMode;
        let cfg = NetConfig {
            heads: 3,
            hidden: 8,
            obs_dim: 4,
            n_actions: 8,
            input_affine: crate::net::identity_input(),
            prior_scale: 0.0,
            prior_hidden: 4,
        };
        let (s0, s1) = ([0.1f32, 0.2, 0.3, 0.4], [0.6f32, 0.7, 0.8, 0.9]);
        let item = |a: u8, state: &[f32], next: &[f32]| {
            let mut t = Transition::from_parts(state, next);
            t.action = a;
            t.next_baseline_action = 2;
            t.mask = 0b111;
            t
        };
        let items: Vec<Transition> = (0..8).map(|a| item(a, &s0, &s1)).collect();
        let learner = |mode| {
            let train = TrainConfig {
                target_mode: mode,
                target_n_thres: 3,
                ..Default::default()
            };
            let counts = TrainCounts::new(CountConfig::default(), 4).unwrap();
            Learner::new(Ensemble::new(cfg, train, 5).unwrap(), counts)
        };
        let (mut b, mut r) = (learner(TargetMode::Bounded), learner(TargetMode::Baseline));
        let keys: Vec<u64> = (0..8).collect();
        b.update(&items, &keys, &[1.0; 8]).unwrap();
        r.update(&items, &keys, &[1.0; 8]).unwrap();
        assert_eq!(b.net.online_to_bytes().unwrap(), r.net.online_to_bytes().unwrap());
        assert_eq!(b.tb.next_allowed, vec![1 << 2; 8]);
        // Train (s1, 5) three times: action 5 becomes a candidate next action at s1.
        for _ in 0..3 {
            b.update(&[item(5, &s1, &s0)], &[8], &[1.0]).unwrap();
        }
        b.update(&items, &keys, &[1.0; 8]).unwrap();
        assert_eq!(b.tb.next_allowed, vec![1 << 2 | 1 << 5; 8]);
        assert!(
            b.update(&items, &keys[..3], &[1.0; 8]).is_err(),
            "keys must match the batch"
        );

        // count = "samples": a stored transition counts once, however often it is trained; a key no
        // buffer could have given is refused, not allocated for.
        let samples = CountConfig {
            count: CountWhat::Samples,
            ..CountConfig::default()
        };
        let mut l = Learner::new(
            Ensemble::new(cfg, TrainConfig::default(), 5).unwrap(),
            TrainCounts::new(samples, 4).unwrap(),
        );
        for _ in 0..3 {
            l.update(&items, &keys, &[1.0; 8]).unwrap();
        }
        assert_eq!(l.counts.total(), 8);
        assert_eq!(l.counts.count(&s0, 5), 1);
        l.update(&items[..1], &[u64::MAX], &[1.0]).unwrap();
        assert_eq!((l.counts.total(), l.refused_keys), (8, 1));
    }

    /// A samples-counting run writes its counted keys with each stage and resumes with them.
    #[test]
    fn counted_keys_travel_with_stages() {
        let sc = Config::default();
        let mut run = tiny();
        run.counts.count = CountWhat::Samples;
        let (a, b) = (tmp("ka"), tmp("kb"));
        let full = train(&sc, &run, &a, TrainOptions::default(), |_| {}).unwrap();
        let st = Stage::load(&full[1]).unwrap();
        assert_eq!(st.counts.config().count, CountWhat::Samples);
        assert_eq!(
            st.counted.len(),
            st.counts.total(),
            "one count per distinct trained key"
        );
        assert!(st.counts.total() < 250 * 64, "repeated samples are not counted again");
        let opts = |resume, stop_at| TrainOptions {
            resume,
            stop_at,
            ..Default::default()
        };
        train(&sc, &run, &b, opts(false, Some(300)), |_| {}).unwrap();
        let rest = train(&sc, &run, &b, opts(true, None), |_| {}).unwrap();
        for f in ["counts.bin", COUNTED_FILE, "ensemble.safetensors"] {
            assert_eq!(
                std::fs::read(full[1].join(f)).unwrap(),
                std::fs::read(rest[0].join(f)).unwrap(),
                "{f}"
            );
        }
        std::fs::remove_file(full[1].join(COUNTED_FILE)).unwrap();
        assert!(Stage::load(&full[1]).err().unwrap().contains("counted.bin"));
        std::fs::remove_dir_all(a).unwrap();
        std::fs::remove_dir_all(b).unwrap();
    }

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
        let sa = train(&sc, &tiny(), &a, TrainOptions::default(), |_| {}).unwrap();
        let sb = train(&sc, &tiny(), &b, TrainOptions::default(), |_| {}).unwrap();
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
            let s = sim::episode_seed(77, i);
            let mut u = Ubrl::new(
                &stage.net,
                &stage.counts,
                UbrlParams {
                    p_thres: 1.0,
                    n_thres: 0,
                    ..Default::default()
                },
            );
            let ru = sim::run_episode(&scn, s, &mut u);
            let rb = sim::run_episode(&scn, s, &mut sim::Baseline);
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
    fn an_interrupted_run_resumes_bit_for_bit() {
        let sc = Config::default();
        let (a, b) = (tmp("ra"), tmp("rb"));
        let full = train(&sc, &tiny(), &a, TrainOptions::default(), |_| {}).unwrap();
        let first = train(
            &sc,
            &tiny(),
            &b,
            TrainOptions {
                resume: false,
                stop_at: Some(300),
                ..Default::default()
            },
            |_| {},
        )
        .unwrap();
        assert_eq!(first.len(), 1);
        assert!(first[0].join(BUFFER_FILE).is_file());
        // Without --resume an existing run is refused rather than overwritten.
        let e = train(&sc, &tiny(), &b, TrainOptions::default(), |_| {}).unwrap_err();
        assert!(e.to_string().contains("already holds stages"), "{e}");
        // A different config is refused too.
        let mut other = tiny();
        other.replay_ratio = 0.25;
        let e = train(
            &sc,
            &other,
            &b,
            TrainOptions {
                resume: true,
                stop_at: None,
                ..Default::default()
            },
            |_| {},
        )
        .unwrap_err();
        assert!(e.to_string().contains("different config"), "{e}");
        let rest = train(
            &sc,
            &tiny(),
            &b,
            TrainOptions {
                resume: true,
                stop_at: None,
                ..Default::default()
            },
            |_| {},
        )
        .unwrap();
        assert_eq!(rest.len(), 1);
        for f in ["ensemble.safetensors", "counts.bin", BUFFER_FILE, RESUME_FILE] {
            assert_eq!(
                std::fs::read(full[1].join(f)).unwrap(),
                std::fs::read(rest[0].join(f)).unwrap(),
                "{f} differs after resuming"
            );
        }
        assert!(!first[0].join(BUFFER_FILE).exists(), "older stages drop the buffer");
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

/// TD-learning sanity check (a `cargo test`, seconds): a deterministic chain of `len` decisions whose
/// last pays 1, replayed through the run's own n-step assembly, prioritized buffer, β schedule and
/// learner for `updates` updates. Returns the largest error of the heads' mean Q(s_k, a_k) against
/// the true γ^(len − 1 − k) over the chain's states.
#[cfg(test)]
pub(crate) fn chain_value_error(run: &RunConfig, len: u32, updates: u64) -> f64 {
    use crate::net::NetConfig;
    use crate::nstep::NStep;
    use rand::Rng;
    let cfg = NetConfig {
        heads: 4,
        hidden: 64,
        obs_dim: 4,
        n_actions: 8,
        input_affine: crate::net::identity_input(),
        prior_scale: 0.0,
        prior_hidden: crate::net::PRIOR_HIDDEN,
    };
    let obs = |k: u32| {
        let x = k as f32 / len as f32;
        [x, 1.0 - x, (k % 2) as f32, 0.5]
    };
    let mut learner = Learner::new(
        Ensemble::new(cfg, run.train, 1).unwrap(),
        TrainCounts::new(run.counts, cfg.obs_dim).unwrap(),
    );
    let mut buffer = PrioritizedBuffer::new(BufferConfig {
        capacity: 100_000,
        alpha: run.alpha,
        eps: 1e-6,
    })
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut nstep = NStep::new(run.n_step, run.train.gamma);
    let (mut frames, mut done_updates, mut batch, mut out) = (0u64, 0u64, Batch::default(), Vec::new());
    while done_updates < updates {
        let k = (frames % len as u64) as u32;
        let mut t = Transition::from_parts(&obs(k), &obs(k + 1));
        let last = k + 1 == len;
        t.reward = last as u8 as f32;
        t.done = last as u8;
        t.mask = (0..cfg.heads)
            .filter(|_| rng.gen_bool(run.bootstrap_p))
            .fold(0, |m, e| m | 1 << e);
        nstep.push(t, last, &mut out);
        for t in out.drain(..) {
            buffer.insert(&t);
        }
        frames += 1;
        while done_updates < updates_due(run, frames).min(updates) {
            buffer
                .sample_into(run.batch_size, beta_at(run, frames), &mut rng, &mut batch)
                .unwrap();
            let rep = learner.update(&batch.items, &batch.keys, &batch.weights).unwrap();
            buffer.update_priorities(&batch.keys, &rep.priorities).unwrap();
            done_updates += 1;
        }
    }
    (0..len)
        .map(|k| {
            let q = learner.net.q(&obs(k)).unwrap();
            let mean = q.iter().map(|h| h[0] as f64).sum::<f64>() / q.len() as f64;
            (mean - (run.train.gamma as f64).powi((len - 1 - k) as i32)).abs()
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod td_sanity {
    use super::*;
    use crate::net::TrainConfig;

    /// The value of the first decision of a 40-decision episode reaches the discounted terminal
    /// reward within 3,000 updates with the default settings. One-step targets with a target copy
    /// every 1,000 updates (the old defaults) move the reward back about one decision per copy.
    #[test]
    fn the_first_decision_learns_the_discounted_terminal_reward() {
        let run = RunConfig {
            learning_starts: 500,
            ..RunConfig::default()
        };
        let err = chain_value_error(&run, 40, 3000);
        eprintln!("defaults: largest |mean Q − γ^(T−1−k)| over the chain {err:.4}");
        assert!(err < 0.1, "the chain's values are off by {err:.3}");
        let old = RunConfig {
            n_step: 1,
            train: TrainConfig {
                target_every: 1000,
                target_tau: 0.0,
                ..run.train
            },
            ..run.clone()
        };
        let err_old = chain_value_error(&old, 40, 3000);
        eprintln!("one-step, hard copies every 1000: {err_old:.4}");
        assert!(
            err_old > 2.0 * err,
            "the old defaults are not measurably worse here: {err_old:.3} vs {err:.3}"
        );
    }
}

#[cfg(test)]
mod prior_tests {
    use super::*;
    use crate::config::{NetInput, PRIOR_SCALE};

    /// Observations of a few baseline episodes.
    fn states(sc: &Scenario) -> Vec<Vec<f32>> {
        let mut out = Vec::new();
        for i in 0..4 {
            let mut ep = sc.episode(sim::episode_seed(11, i));
            loop {
                let mut o = Vec::new();
                ep.observation(&mut o);
                out.push(o);
                let a = ep.baseline_action();
                if ep.step(a).unwrap().outcome.is_some() {
                    break;
                }
            }
        }
        out
    }

    fn mean_variance(net: &Ensemble, states: &[Vec<f32>]) -> f64 {
        let mut sum = 0.0;
        let mut n = 0;
        for s in states {
            let q = net.q(s).unwrap();
            for a in 0..q[0].len() {
                sum += crate::ubrl::mean_var(&q, a).1 as f64;
                n += 1;
            }
        }
        sum / n as f64
    }

    /// Fit every head to Q = 0.5 on the observations of a few baseline episodes; return the mean
    /// variance across heads there and at observations drawn uniformly from the box.
    fn fit_and_measure(prior_scale: f32) -> (f64, f64) {
        use rand::Rng;
        let cfg = sim::Config::default();
        let sc = Scenario::new(cfg.clone());
        let st = states(&sc);
        let run = RunConfig {
            prior_scale,
            net_input: NetInput::Physical,
            ..RunConfig::default()
        };
        let mut net = Ensemble::new(run.net_config(&cfg), run.train, 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let d = cfg.obs_dim();
        for _ in 0..400 {
            let mut b = TrainBatch::default();
            for _ in 0..64 {
                let s = &st[rng.gen_range(0..st.len())];
                b.states.extend_from_slice(s);
                b.next_states.extend_from_slice(s);
                b.actions.push(rng.gen_range(0..cfg.n_actions() as u8));
                b.next_baseline_actions.push(0);
                b.rewards.push(0.5);
                b.dones.push(true);
                b.weights.push(1.0);
                b.masks.push(u16::MAX);
                b.next_allowed.push(u16::MAX);
            }
            net.step(&b).unwrap();
        }
        let far: Vec<Vec<f32>> = (0..200).map(|_| (0..d).map(|_| rng.gen()).collect()).collect();
        (mean_variance(&net, &st), mean_variance(&net, &far))
    }

    #[test]
    fn the_prior_keeps_heads_apart_away_from_the_data() {
        let (near_p, far_p) = fit_and_measure(PRIOR_SCALE);
        let (near_0, far_0) = fit_and_measure(0.0);
        eprintln!("variance with prior: data {near_p:.5}, away {far_p:.5}; without: data {near_0:.5}, away {far_0:.5}");
        // Where there is data the heads agree, with or without the prior...
        assert!(near_p < 0.05 && near_0 < 0.05);
        // ...away from it the prior keeps them apart, by more than the rule's σ_thres.
        assert!(far_p > 0.05, "{far_p}");
        assert!(far_p > far_0, "{far_p} vs {far_0}");
    }
}
