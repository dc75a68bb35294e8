//! One exploring simulated actor (paper Alg. 1, the acting half): the lattice-guarded exploration
//! rule on the episode's head, and the masked transition it produces. The single-process trainer
//! and the `actor` process both step this type, so the two modes share one acting code path.

use crate::config::RunConfig;
use crate::counts::TrainCounts;
use crate::net::{Ensemble, NetError};
use crate::nstep::NStep;
use crate::ubrl::{explore, ExploreBranch, ExploreParams, Held};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay_core::Transition;
use sim::{episode_seed, Episode, Outcome, Scenario};

/// The weights and counts an actor acts with, and the version they carry.
pub struct Model {
    pub net: Ensemble,
    pub counts: TrainCounts,
    pub version: u64,
}

impl Model {
    pub fn view(&self) -> ModelRef<'_> {
        ModelRef {
            net: &self.net,
            counts: &self.counts,
            version: self.version,
        }
    }
}

/// A borrowed [`Model`] (the single-process trainer lends its learner's live weights).
#[derive(Clone, Copy)]
pub struct ModelRef<'a> {
    pub net: &'a Ensemble,
    pub counts: &'a TrainCounts,
    pub version: u64,
}

/// What one decision produced.
pub struct StepOut {
    /// The n-step records this decision completed, oldest first: none while the window fills, one
    /// per decision after that, and the rest of the window when the episode ends.
    pub transitions: Vec<Transition>,
    pub branch: ExploreBranch,
    /// Set when this decision ended the episode.
    pub outcome: Option<Outcome>,
}

/// An exploring actor: its episode, its per-episode head and its own random stream.
pub struct Worker {
    pub id: u32,
    base: u64,
    /// Cycled episodes: `Scenario::episode_key(run seed, 0..k)` (base, k): the first k of
    /// `repeat_cases`, or the whole case library.
    cases: Option<(u64, u64)>,
    /// A time limit ends the episode without making its last state terminal.
    bootstrap_timeouts: bool,
    nstep: NStep,
    ep: Episode,
    pub episodes: u64,
    head: usize,
    heads: usize,
    bootstrap_p: f64,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    /// Actions of the current episode so far (to rebuild it on resume).
    actions: Vec<u8>,
    /// A random action being held across decisions (`ExploreParams::hold`).
    held: Option<Held>,
}

/// A worker's resumable state.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorkerState {
    pub id: u32,
    pub episodes: u64,
    pub head: usize,
    /// ChaCha word position, high and low halves.
    pub rng_word_pos: [u64; 2],
    pub actions: Vec<u8>,
    /// A random action being held (absent in checkpoints from before holds existed).
    #[serde(default)]
    pub held: Option<Held>,
    /// One-step records of the current episode still waiting in the n-step window (their bytes).
    #[serde(default)]
    pub pending: Vec<Vec<u8>>,
}

impl Worker {
    /// Actor `id` of `run`, its own draws seeded `seed`: its episodes and draws depend on nothing
    /// else. With `run.repeat_cases = k` it cycles the run's first k evaluation episodes
    /// (`sc.episode_key(run.seed, i)`), starting at case `id mod k`; in the case world, without
    /// `repeat_cases`, it cycles the whole library the same way.
    pub fn new(sc: &Scenario, seed: u64, id: u32, run: &RunConfig) -> Worker {
        let base = seed.wrapping_mul(1_000_003).wrapping_add(id as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(base ^ 0xac70);
        let cases = match (run.repeat_cases, sc.n_cases() as u64) {
            (0, 0) => None,
            (0, n) => Some((run.seed, n)),
            (k, _) => Some((run.seed, k)),
        };
        let first = cycle_key(sc, base, cases, id, 0);
        Worker {
            id,
            base,
            cases,
            bootstrap_timeouts: run.bootstrap_timeouts,
            nstep: NStep::new(run.n_step, run.train.gamma),
            ep: sc.episode(first),
            episodes: 0,
            head: rng.gen_range(0..run.heads),
            heads: run.heads,
            bootstrap_p: run.bootstrap_p,
            rng,
            obs: Vec::new(),
            next_obs: Vec::new(),
            actions: Vec::new(),
            held: None,
        }
    }

    /// Everything needed to rebuild this worker exactly (a resumed single-process run).
    pub fn state(&self) -> WorkerState {
        let pos = self.rng.get_word_pos();
        WorkerState {
            id: self.id,
            episodes: self.episodes,
            head: self.head,
            rng_word_pos: [(pos >> 64) as u64, pos as u64],
            actions: self.actions.clone(),
            held: self.held,
            pending: self.nstep.pending().map(|t| t.as_bytes().to_vec()).collect(),
        }
    }

    /// The records still in the n-step window, spanning to the latest decision (an actor stopping
    /// mid-episode delivers them rather than dropping them).
    pub fn flush(&mut self) -> Vec<Transition> {
        let mut out = Vec::new();
        self.nstep.flush(&mut out);
        out
    }

    /// Key of this worker's `i`-th episode.
    fn episode_key(&self, sc: &Scenario, i: u64) -> u64 {
        cycle_key(sc, self.base, self.cases, self.id, i)
    }

    /// Rebuild a worker from [`state`](Self::state): the episode is re-simulated from its seed with
    /// the recorded actions (episodes are pure functions of seed and actions), so it continues exactly.
    pub fn restore(sc: &Scenario, seed: u64, run: &RunConfig, st: &WorkerState) -> Result<Worker, String> {
        let mut w = Worker::new(sc, seed, st.id, run);
        w.episodes = st.episodes;
        w.head = st.head;
        w.rng
            .set_word_pos(((st.rng_word_pos[0] as u128) << 64) | st.rng_word_pos[1] as u128);
        let pending = st
            .pending
            .iter()
            .map(|b| Transition::from_bytes(b).ok_or_else(|| format!("a pending record of {} bytes", b.len())))
            .collect::<Result<Vec<_>, _>>()?;
        if pending.len() >= run.n_step as usize {
            return Err(format!("{} pending records for n = {}", pending.len(), run.n_step));
        }
        w.nstep.restore(pending);
        w.ep = sc.episode(w.episode_key(sc, w.episodes));
        for &a in &st.actions {
            w.ep.step(a as usize).expect("recorded actions are valid");
        }
        w.actions = st.actions.clone();
        w.held = st.held;
        Ok(w)
    }

    /// One decision. Without a model (no weights received yet) the actor drives the baseline, whose
    /// transitions are as valid for training as any other. `frames` drives the ε schedule.
    pub fn step(
        &mut self,
        sc: &Scenario,
        model: Option<ModelRef<'_>>,
        frames: u64,
        params: &ExploreParams,
    ) -> Result<StepOut, NetError> {
        let a_rb = self.ep.baseline_action();
        self.ep.observation(&mut self.obs);
        let (a, branch, version) = match model {
            Some(m) => {
                let q = m.net.q(&self.obs)?;
                let n_rb = m.counts.count(&self.obs, a_rb);
                let (a, b) = explore(&q, self.head, a_rb, n_rb, frames, params, &mut self.held, &mut self.rng);
                (a, b, m.version)
            }
            None => (a_rb, ExploreBranch::Baseline, 0),
        };
        let info = self.ep.step(a).expect("exploration picks valid actions");
        self.actions.push(a as u8);
        let ended = info.outcome.is_some();
        // A time limit is not a terminal state (the observation holds no clock): the learner
        // bootstraps from the last state, which needs its baseline action.
        let done = ended && !(self.bootstrap_timeouts && info.outcome == Some(Outcome::Timeout));
        let next_rb = if done { a_rb } else { self.ep.baseline_action() };
        self.ep.observation(&mut self.next_obs);
        let mut t = Transition::from_parts(&self.obs, &self.next_obs);
        t.action = a as u8;
        t.reward = info.reward;
        t.done = done as u8;
        t.next_baseline_action = next_rb as u8;
        t.mask = (0..self.heads)
            .filter(|_| self.rng.gen_bool(self.bootstrap_p))
            .fold(0u16, |m, e| m | 1 << e);
        t.actor_id = self.id;
        t.episode_id = self.episodes;
        t.step = self.ep.steps - 1;
        t.policy_version = version;
        let mut transitions = Vec::new();
        self.nstep.push(t, ended, &mut transitions);
        if ended {
            self.actions.clear();
            self.held = None;
            self.episodes += 1;
            self.ep = sc.episode(self.episode_key(sc, self.episodes));
            self.head = self.rng.gen_range(0..self.heads);
        }
        Ok(StepOut {
            transitions,
            branch,
            outcome: info.outcome,
        })
    }
}

/// Key of episode `i` of worker `id` (own stream `base`, or case `(id + i) mod k` of `cases`).
fn cycle_key(sc: &Scenario, base: u64, cases: Option<(u64, u64)>, id: u32, i: u64) -> u64 {
    match cases {
        Some((seed, k)) => sc.episode_key(seed, (id as u64 % k + i % k) % k),
        None => episode_seed(base, i),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_model_the_worker_drives_the_baseline_reproducibly() {
        let sc = Scenario::new(sim::Config::default());
        let run = |seed| {
            let one_step = RunConfig {
                n_step: 1,
                ..RunConfig::default()
            };
            let mut w = Worker::new(&sc, seed, 3, &one_step);
            let mut out = Vec::new();
            let mut ends = 0;
            while ends < 2 {
                let s = w.step(&sc, None, 0, &ExploreParams::default()).unwrap();
                assert_eq!(s.branch, ExploreBranch::Baseline);
                assert_eq!(s.transitions.len(), 1, "one-step records come out at once");
                assert_eq!(s.transitions[0].actor_id, 3);
                assert!(s.transitions[0].mask < 1 << 10);
                ends += s.outcome.is_some() as usize;
                out.extend(s.transitions);
            }
            out
        };
        let (a, b) = (run(5), run(5));
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(&b).all(|(x, y)| x.as_bytes() == y.as_bytes()));
        assert_eq!(a.last().unwrap().episode_id, 1, "episodes are counted per worker");
        assert!(run(6).len() != a.len() || run(6)[0].as_bytes() != a[0].as_bytes());
    }

    #[test]
    fn a_restored_worker_continues_exactly() {
        let sc = Scenario::new(sim::Config::default());
        let p = ExploreParams::default();
        // n-step records: the snapshot holds the window of the unfinished episode.
        let run = RunConfig {
            n_step: 5,
            ..RunConfig::default()
        };
        let mut w = Worker::new(&sc, 9, 1, &run);
        for _ in 0..37 {
            w.step(&sc, None, 0, &p).unwrap();
        }
        let st = w.state();
        assert!(!st.actions.is_empty(), "the snapshot is taken mid-episode");
        assert_eq!(st.pending.len(), 4, "the window holds n - 1 records");
        let json = serde_json::to_string(&st).unwrap();
        let mut r = Worker::restore(&sc, 9, &run, &serde_json::from_str(&json).unwrap()).unwrap();
        for _ in 0..300 {
            let (a, b) = (w.step(&sc, None, 0, &p).unwrap(), r.step(&sc, None, 0, &p).unwrap());
            assert_eq!(a.transitions.len(), b.transitions.len());
            for (x, y) in a.transitions.iter().zip(&b.transitions) {
                assert_eq!(x.as_bytes(), y.as_bytes());
            }
        }
    }

    /// A snapshot taken in the middle of a held random action resumes inside the hold.
    #[test]
    fn a_worker_restored_mid_hold_continues_the_hold() {
        let sc = Scenario::new(sim::Config::default());
        let run = crate::config::RunConfig::default();
        let model = Model {
            net: Ensemble::new(run.net_config(&sc.cfg), run.train, 1).unwrap(),
            counts: TrainCounts::new(run.counts, sc.cfg.obs_dim()).unwrap(),
            version: 1,
        };
        let p = ExploreParams {
            eps_mode: crate::ubrl::EpsMode::Always,
            eps_start: 0.5,
            hold: 12,
            ..ExploreParams::default()
        };
        let mut w = Worker::new(&sc, 4, 0, &run);
        let mut steps = 0;
        while w.held.is_none_or(|h| h.left < 3) {
            w.step(&sc, Some(model.view()), 0, &p).unwrap();
            steps += 1;
            assert!(steps < 5000, "no hold of 3 or more decisions started");
        }
        let json = serde_json::to_string(&w.state()).unwrap();
        let mut r = Worker::restore(&sc, 4, &run, &serde_json::from_str(&json).unwrap()).unwrap();
        assert_eq!(r.held, w.held);
        for k in 0..200 {
            let (a, b) = (
                w.step(&sc, Some(model.view()), 0, &p).unwrap(),
                r.step(&sc, Some(model.view()), 0, &p).unwrap(),
            );
            if k < 3 {
                assert_eq!(a.branch, ExploreBranch::Random, "decision {k} is still held");
            }
            assert_eq!(a.transitions.len(), b.transitions.len());
            for (x, y) in a.transitions.iter().zip(&b.transitions) {
                assert_eq!(x.as_bytes(), y.as_bytes());
            }
        }
    }

    /// A time limit ends the episode but is not terminal: the flushed records bootstrap (done = 0)
    /// from the last state, with its baseline action; with `bootstrap_timeouts = false` they do not.
    #[test]
    fn a_time_limit_bootstraps_unless_told_otherwise() {
        let mut cfg = sim::Config::default();
        cfg.sim.time_limit = 1.0;
        let sc = Scenario::new(cfg);
        let last_records = |bootstrap_timeouts: bool| {
            let run = RunConfig {
                n_step: 4,
                bootstrap_timeouts,
                ..RunConfig::default()
            };
            let mut w = Worker::new(&sc, 3, 0, &run);
            let mut all = Vec::new();
            loop {
                let s = w.step(&sc, None, 0, &ExploreParams::default()).unwrap();
                all.extend(s.transitions);
                if let Some(o) = s.outcome {
                    assert_eq!(o, Outcome::Timeout);
                    return all;
                }
            }
        };
        let on = last_records(true);
        assert_eq!(on.len(), 10, "1 s at 10 Hz: every decision starts one record");
        assert!(on.iter().all(|t| t.done == 0));
        assert_eq!(
            on.iter().rev().take(4).map(|t| t.horizon).collect::<Vec<_>>(),
            vec![1, 2, 3, 4]
        );
        let off = last_records(false);
        assert!(off.iter().rev().take(4).all(|t| t.done == 1));
        assert!(off.iter().take(6).all(|t| t.done == 0));
    }

    /// Step `w` with the baseline (no model) to the end of its episode.
    fn finish_episode(w: &mut Worker, sc: &Scenario) {
        while w
            .step(sc, None, 0, &ExploreParams::default())
            .unwrap()
            .outcome
            .is_none()
        {}
    }

    /// The case world: K workers cycle the whole library (no `repeat_cases`), each case index
    /// equally often over whole cycles, worker `id` starting at the order's case `id`.
    #[test]
    fn the_case_library_is_cycled_equally_by_every_actor() {
        let mut cfg = sim::Config::default();
        cfg.scenario.kind = sim::WorldKind::Cases;
        let lib = sim::CaseLibrary::from_toml(
            "[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 30.0\n[[case]]\n[[case.vehicle]]\nside = \"right\"\noffset = 20.0\n[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 10.0\n[[case.vehicle]]\nside = \"right\"\noffset = 40.0\n",
        )
        .unwrap();
        cfg.scenario.cases = Some(lib);
        cfg.scenario.library = "three.toml".into();
        cfg.validate().unwrap();
        let sc = Scenario::new(cfg);
        let (k, actors, cycles) = (3u64, 2u32, 2u64);
        let run = RunConfig {
            n_step: 1,
            ..RunConfig::default()
        };
        let mut visits = vec![0u64; k as usize];
        for id in 0..actors {
            let mut w = Worker::new(&sc, 99, id, &run);
            for e in 0..k * cycles {
                assert_eq!(
                    w.ep.seed,
                    sc.episode_key(0, (id as u64 + e) % k),
                    "actor {id}, episode {e}"
                );
                visits[w.ep.seed as usize] += 1;
                finish_episode(&mut w, &sc);
            }
        }
        assert_eq!(visits, vec![actors as u64 * cycles; k as usize]);
    }

    /// `repeat_cases = k`: K workers cycle the run's first k evaluation episodes, each case equally
    /// often over whole cycles, worker `id` starting at case `id mod k`.
    #[test]
    fn repeated_cases_are_visited_equally() {
        let sc = Scenario::new(sim::Config::default());
        let (k, actors, cycles) = (3u64, 2u32, 2u64);
        let run = RunConfig {
            repeat_cases: k,
            seed: 41,
            n_step: 1,
            ..RunConfig::default()
        };
        let cases: Vec<u64> = (0..k).map(|i| episode_seed(41, i)).collect();
        let mut visits = vec![0u64; k as usize];
        for id in 0..actors {
            let mut w = Worker::new(&sc, 1234, id, &run);
            for e in 0..k * cycles {
                let case = cases.iter().position(|&c| c == w.ep.seed).expect("a training case");
                assert_eq!(case as u64, (id as u64 + e) % k, "actor {id}, episode {e}");
                visits[case] += 1;
                finish_episode(&mut w, &sc);
            }
        }
        assert_eq!(visits, vec![actors as u64 * cycles; k as usize]);
        // Episodes of a case are the same episode: the baseline drives them identically.
        let mut a = Worker::new(&sc, 1, 0, &run);
        let mut b = Worker::new(&sc, 2, 0, &run);
        loop {
            let (x, y) = (
                a.step(&sc, None, 0, &ExploreParams::default()).unwrap(),
                b.step(&sc, None, 0, &ExploreParams::default()).unwrap(),
            );
            assert_eq!(x.transitions[0].state, y.transitions[0].state);
            if x.outcome.is_some() {
                break;
            }
        }
    }
}
