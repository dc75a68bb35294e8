//! One exploring simulated actor (paper Alg. 1, the acting half): the lattice-guarded exploration
//! rule on the episode's head, and the masked transition it produces. The single-process trainer
//! and the `actor` process both step this type, so the two modes share one acting code path.

use crate::counts::TrainCounts;
use crate::net::{Ensemble, NetError};
use crate::ubrl::{explore, ExploreBranch, ExploreParams, Held};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay::Transition;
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
    pub transition: Transition,
    pub branch: ExploreBranch,
    /// Set when this decision ended the episode.
    pub outcome: Option<Outcome>,
}

/// An exploring actor: its episode, its per-episode head and its own random stream.
pub struct Worker {
    pub id: u32,
    base: u64,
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
}

impl Worker {
    /// Actor `id` of a run seeded `seed`: its episodes and draws depend on nothing else.
    pub fn new(sc: &Scenario, seed: u64, id: u32, heads: usize, bootstrap_p: f64) -> Worker {
        let base = seed.wrapping_mul(1_000_003).wrapping_add(id as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(base ^ 0xac70);
        Worker {
            id,
            base,
            ep: sc.episode(episode_seed(base, 0)),
            episodes: 0,
            head: rng.gen_range(0..heads),
            heads,
            bootstrap_p,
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
        }
    }

    /// Rebuild a worker from [`state`](Self::state): the episode is re-simulated from its seed with
    /// the recorded actions (episodes are pure functions of seed and actions), so it continues exactly.
    pub fn restore(sc: &Scenario, seed: u64, heads: usize, bootstrap_p: f64, st: &WorkerState) -> Worker {
        let mut w = Worker::new(sc, seed, st.id, heads, bootstrap_p);
        w.episodes = st.episodes;
        w.head = st.head;
        w.rng
            .set_word_pos(((st.rng_word_pos[0] as u128) << 64) | st.rng_word_pos[1] as u128);
        w.ep = sc.episode(episode_seed(w.base, w.episodes));
        for &a in &st.actions {
            w.ep.step(a as usize).expect("recorded actions are valid");
        }
        w.actions = st.actions.clone();
        w.held = st.held;
        w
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
        let done = info.outcome.is_some();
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
        if done {
            self.actions.clear();
            self.held = None;
            self.episodes += 1;
            self.ep = sc.episode(episode_seed(self.base, self.episodes));
            self.head = self.rng.gen_range(0..self.heads);
        }
        Ok(StepOut {
            transition: t,
            branch,
            outcome: info.outcome,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_model_the_worker_drives_the_baseline_reproducibly() {
        let sc = Scenario::new(sim::Config::default());
        let run = |seed| {
            let mut w = Worker::new(&sc, seed, 3, 10, 0.8);
            let mut out = Vec::new();
            let mut ends = 0;
            while ends < 2 {
                let s = w.step(&sc, None, 0, &ExploreParams::default()).unwrap();
                assert_eq!(s.branch, ExploreBranch::Baseline);
                assert_eq!(s.transition.actor_id, 3);
                assert!(s.transition.mask < 1 << 10);
                ends += s.outcome.is_some() as usize;
                out.push(s.transition);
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
        let mut w = Worker::new(&sc, 9, 1, 10, 0.8);
        for _ in 0..37 {
            w.step(&sc, None, 0, &p).unwrap();
        }
        let st = w.state();
        assert!(!st.actions.is_empty(), "the snapshot is taken mid-episode");
        let json = serde_json::to_string(&st).unwrap();
        let mut r = Worker::restore(&sc, 9, 10, 0.8, &serde_json::from_str(&json).unwrap());
        for _ in 0..300 {
            let (a, b) = (w.step(&sc, None, 0, &p).unwrap(), r.step(&sc, None, 0, &p).unwrap());
            assert_eq!(a.transition.as_bytes(), b.transition.as_bytes());
        }
    }

    /// A snapshot taken in the middle of a held random action resumes inside the hold.
    #[test]
    fn a_worker_restored_mid_hold_continues_the_hold() {
        let sc = Scenario::new(sim::Config::default());
        let run = crate::train::RunConfig::default();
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
        let mut w = Worker::new(&sc, 4, 0, 10, 0.8);
        let mut steps = 0;
        while w.held.is_none_or(|h| h.left < 3) {
            w.step(&sc, Some(model.view()), 0, &p).unwrap();
            steps += 1;
            assert!(steps < 5000, "no hold of 3 or more decisions started");
        }
        let json = serde_json::to_string(&w.state()).unwrap();
        let mut r = Worker::restore(&sc, 4, 10, 0.8, &serde_json::from_str(&json).unwrap());
        assert_eq!(r.held, w.held);
        for k in 0..200 {
            let (a, b) = (
                w.step(&sc, Some(model.view()), 0, &p).unwrap(),
                r.step(&sc, Some(model.view()), 0, &p).unwrap(),
            );
            if k < 3 {
                assert_eq!(a.branch, ExploreBranch::Random, "decision {k} is still held");
            }
            assert_eq!(a.transition.as_bytes(), b.transition.as_bytes());
        }
    }
}
