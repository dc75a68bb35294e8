//! One episode of the unprotected left turn: planning with state continuity, stepping, termination,
//! reward, and the two rule-based policies (the lattice baseline and the privileged oracle).

use crate::cases::CaseLibrary;
use crate::config::Config;
use crate::map::Map;
use crate::obs::observe;
use crate::planner::{FrenetState, PlanSet, Planner};
use crate::poly::Bc;
use crate::traj::Trajectory;
use crate::world::{Event, World};
use serde::Serialize;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("unknown action {action}: this configuration has {n} actions (0..={last})", last = .n - 1)]
    UnknownAction { action: usize, n: usize },
    #[error("the episode is over ({0:?}); start a new one")]
    Finished(Outcome),
}

/// How an episode ended. `Timeout` (the time limit) counts as stuck in every success metric.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Success,
    Collision,
    Stuck,
    Timeout,
}

impl Outcome {
    /// Reward of the terminal transition (paper Table II: success 1, collision 0, stuck 0).
    pub fn reward(self) -> f32 {
        match self {
            Outcome::Success => 1.0,
            _ => 0.0,
        }
    }
    pub fn is_stuck(self) -> bool {
        matches!(self, Outcome::Stuck | Outcome::Timeout)
    }
}

/// Result of one decision step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    pub reward: f32,
    pub outcome: Option<Outcome>,
}

impl StepInfo {
    pub fn done(&self) -> bool {
        self.outcome.is_some()
    }
}

/// Where a scenario's episodes come from: `ScenarioConfig::kind` resolved, with the data each kind
/// needs (the one place that tells the worlds apart at run time; a new kind is an arm here).
#[derive(Clone, Debug)]
pub enum Source {
    /// Open traffic: an episode is a seed.
    Open,
    /// The case library (jitter applied) and its interleaved evaluation order: an episode is a case.
    Cases {
        library: Arc<CaseLibrary>,
        order: Arc<Vec<u32>>,
    },
}

/// Shared, immutable per-config data: the validated config, the map, the planner and where the
/// episodes come from.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub cfg: Arc<Config>,
    pub map: Arc<Map>,
    pub planner: Arc<Planner>,
    pub source: Source,
}

impl Scenario {
    /// `cfg` must already be validated (every loader does that).
    pub fn new(cfg: Config) -> Scenario {
        let map = Arc::new(Map::new(&cfg));
        let planner = Arc::new(Planner::new(&cfg));
        let source = match cfg.scenario.library() {
            None => Source::Open,
            Some(l) => Source::Cases {
                order: Arc::new(l.order()),
                library: Arc::new(l),
            },
        };
        Scenario {
            cfg: Arc::new(cfg),
            map,
            planner,
            source,
        }
    }

    /// The case library, in the case world.
    pub fn library(&self) -> Option<&CaseLibrary> {
        match &self.source {
            Source::Open => None,
            Source::Cases { library, .. } => Some(library),
        }
    }

    /// Episode `key`: a seed in open traffic, a case index (modulo the library) in the case world.
    pub fn episode(&self, key: u64) -> Episode {
        Episode::new(self, key)
    }

    /// The key of episode `i` of an evaluation or a training cycle with base seed `base`: a derived
    /// seed in open traffic ([`episode_seed`]); in the case world the `i`-th case of the library's
    /// interleaved order, cycling (the base seed plays no part: the cases are the experiment).
    pub fn episode_key(&self, base: u64, i: u64) -> u64 {
        match &self.source {
            Source::Open => episode_seed(base, i),
            Source::Cases { order, .. } => order[(i % order.len() as u64) as usize] as u64,
        }
    }

    /// Number of cases in the library (0 in open traffic): one evaluation covers each once.
    pub fn n_cases(&self) -> usize {
        match &self.source {
            Source::Open => 0,
            Source::Cases { order, .. } => order.len(),
        }
    }

    /// Group (vehicle count) of episode `key` in the case world.
    pub fn case_group(&self, key: u64) -> Option<usize> {
        let lib = self.library()?;
        Some(lib.group((key % lib.cases.len() as u64) as usize))
    }
}

/// A running episode.
#[derive(Clone, Debug)]
pub struct Episode {
    pub seed: u64,
    pub world: World,
    planner: Arc<Planner>,
    last: Option<Trajectory>,
    plan: Option<PlanSet>,
    pub steps: u32,
    stopped_time: f64,
    outcome: Option<Outcome>,
    hash: u64,
}

impl Episode {
    pub fn new(sc: &Scenario, seed: u64) -> Episode {
        let world = match &sc.source {
            Source::Cases { library, .. } => {
                let case = (seed % library.cases.len() as u64) as usize;
                World::from_case(sc.cfg.clone(), sc.map.clone(), library, case)
            }
            Source::Open => World::new(sc.cfg.clone(), sc.map.clone(), seed),
        };
        let mut hash = 0xcbf29ce484222325;
        world.hash_into(&mut hash);
        Episode {
            seed,
            world,
            planner: sc.planner.clone(),
            last: None,
            plan: None,
            steps: 0,
            stopped_time: 0.0,
            outcome: None,
            hash,
        }
    }

    pub fn cfg(&self) -> &Config {
        &self.world.cfg
    }

    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// Fingerprint of every state visited so far (bit-exact).
    pub fn hash(&self) -> u64 {
        self.hash
    }

    pub fn n_actions(&self) -> usize {
        self.planner.n_lattice() + 1
    }

    /// The Frenet state the next plan starts from: the previous plan's state one decision later
    /// (Werling's state continuity), unless the vehicle has drifted from it; then the measured state.
    fn start_state(&self) -> FrenetState {
        let e = &self.world.ego;
        let tol = self.world.cfg.planner.replan_tolerance;
        if let Some(prev) = &self.last {
            let p = prev.state_at(self.world.cfg.sim.decision_dt);
            if (p.s - e.s).abs() <= tol && (p.v - e.v).abs() <= tol && (p.d - e.d).abs() <= tol {
                return FrenetState {
                    lon: Bc {
                        p: p.s,
                        v: p.s_dot,
                        a: p.a,
                    },
                    lat: Bc {
                        p: p.d,
                        v: p.d_dot,
                        a: p.d_ddot,
                    },
                };
            }
        }
        let rel = crate::geom::wrap_angle(e.yaw - self.world.map.ego_path.pose(e.s).yaw);
        FrenetState {
            lon: Bc {
                p: e.s,
                v: e.v * rel.cos(),
                a: e.acc,
            },
            lat: Bc {
                p: e.d,
                v: e.v * rel.sin(),
                a: 0.0,
            },
        }
    }

    /// The lattice for the current state (computed once per decision).
    pub fn plan(&mut self) -> &PlanSet {
        if self.plan.is_none() {
            let start = self.start_state();
            let w = &self.world;
            self.plan = Some(self.planner.plan(&w.map.ego_path, start, &w.npcs, w.ego.yaw));
        }
        self.plan.as_ref().unwrap()
    }

    /// The baseline policy's action at the current state.
    pub fn baseline_action(&mut self) -> usize {
        self.plan().baseline_action
    }

    /// The observation at the current state (see [`crate::obs`] for the layout).
    pub fn observation(&self, out: &mut Vec<f32>) {
        observe(&self.world, self.stopped_time, out);
    }

    /// Execute action `action` for one decision interval.
    pub fn step(&mut self, action: usize) -> Result<StepInfo, EpisodeError> {
        if let Some(o) = self.outcome {
            return Err(EpisodeError::Finished(o));
        }
        let n = self.n_actions();
        if action >= n {
            return Err(EpisodeError::UnknownAction { action, n });
        }
        self.plan();
        let traj = self.plan.take().unwrap().candidates.swap_remove(action).traj;
        let ev = self.world.advance(&traj, 0.0);
        self.last = Some(traj);
        self.steps += 1;
        self.world.hash_into(&mut self.hash);
        let sim = &self.world.cfg.sim;
        if self.world.ego.v < sim.stuck_speed {
            self.stopped_time += sim.decision_dt;
        } else if self.world.ego.v >= sim.moving_speed {
            self.stopped_time = 0.0;
        }
        let outcome = match ev {
            Event::Collision { .. } => Some(Outcome::Collision),
            Event::Goal => Some(Outcome::Success),
            Event::None if self.stopped_time >= sim.stuck_time - 1e-9 => Some(Outcome::Stuck),
            Event::None if self.world.time >= sim.time_limit - 1e-9 => Some(Outcome::Timeout),
            Event::None => None,
        };
        self.outcome = outcome;
        Ok(StepInfo {
            reward: outcome.map_or(0.0, Outcome::reward),
            outcome,
        })
    }

    /// The privileged oracle: the cheapest action whose true future (a clone of the world, ego
    /// committed to that trajectory over the planning horizon) is collision-free; if none is, the
    /// action that stays collision-free longest.
    pub fn oracle_action(&mut self) -> usize {
        self.plan();
        let plan = self.plan.as_ref().unwrap();
        let horizon = (self.world.cfg.planner.t_end / self.world.cfg.sim.decision_dt).round() as usize;
        let dt = self.world.cfg.sim.decision_dt;
        let order = plan.by_cost.iter().copied().chain(std::iter::once(plan.brake_action()));
        let mut best = (plan.brake_action(), 0usize);
        for i in order {
            let traj = &plan.candidates[i].traj;
            let mut w = self.world.clone();
            let mut survived = horizon;
            for k in 0..horizon {
                match w.advance(traj, k as f64 * dt) {
                    Event::Collision { .. } => {
                        survived = k;
                        break;
                    }
                    Event::Goal => break,
                    Event::None => {}
                }
            }
            if survived == horizon {
                return i;
            }
            if survived > best.1 {
                best = (i, survived);
            }
        }
        best.0
    }
}

/// Something that picks an action each decision.
pub trait Policy {
    fn act(&mut self, ep: &mut Episode) -> usize;
}

/// A policy that decides for many episodes at once (one network pass over all their states), in
/// lockstep evaluation. It must decide for each episode exactly as it would for that episode alone.
pub trait BatchPolicy {
    /// Clears `actions` and pushes one action per episode, in order.
    fn act_batch(&mut self, eps: &mut [Episode], actions: &mut Vec<usize>);
}

/// The lattice planner as a policy: cheapest collision-free candidate, else brake.
#[derive(Clone, Copy, Debug, Default)]
pub struct Baseline;

impl Policy for Baseline {
    fn act(&mut self, ep: &mut Episode) -> usize {
        ep.baseline_action()
    }
}

/// The privileged reference policy (true-future collision checks).
#[derive(Clone, Copy, Debug, Default)]
pub struct Oracle;

impl Policy for Oracle {
    fn act(&mut self, ep: &mut Episode) -> usize {
        ep.oracle_action()
    }
}

/// A hand-written reference rule, not a learner: the baseline, except that once the ego has been
/// stopped for `after` seconds it takes the cheapest candidate whose first predicted collision is
/// more than `horizon` seconds away (the baseline accepts none within its whole planning horizon),
/// else brakes. It uses nothing the planner does not already compute, so it shows how much room
/// the action space leaves above the baseline for a policy that only sees the road.
#[derive(Clone, Copy, Debug)]
pub struct GapRule {
    pub after: f64,
    pub horizon: f64,
}

impl Default for GapRule {
    fn default() -> Self {
        GapRule {
            after: 3.5,
            horizon: 2.0,
        }
    }
}

impl Policy for GapRule {
    fn act(&mut self, ep: &mut Episode) -> usize {
        let waited = ep.stopped_time >= self.after - 1e-9;
        let p = ep.plan();
        if !waited {
            return p.baseline_action;
        }
        p.by_cost
            .iter()
            .copied()
            .find(|&i| p.candidates[i].collision_t.is_none_or(|t| t > self.horizon))
            .unwrap_or(p.brake_action())
    }
}

/// Summary of a finished episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EpisodeSummary {
    pub seed: u64,
    pub outcome: Outcome,
    pub steps: u32,
    pub sim_time: f64,
    pub hash: u64,
}

impl Episode {
    /// What a finished episode reports.
    pub fn summary(&self, outcome: Outcome) -> EpisodeSummary {
        EpisodeSummary {
            seed: self.seed,
            outcome,
            steps: self.steps,
            sim_time: self.world.time,
            hash: self.hash(),
        }
    }
}

/// Run one episode to its end with `policy`.
pub fn run_episode(sc: &Scenario, seed: u64, policy: &mut dyn Policy) -> EpisodeSummary {
    let mut ep = sc.episode(seed);
    loop {
        let a = policy.act(&mut ep);
        let info = ep.step(a).expect("policies return valid actions");
        if let Some(outcome) = info.outcome {
            return ep.summary(outcome);
        }
    }
}

/// One fingerprint of a list of episodes in order (FNV-1a over their state hashes' bytes), so two
/// runs of the same seeds (`eval`, the Python package) compare with one number.
pub fn digest(hashes: impl IntoIterator<Item = u64>) -> u64 {
    hashes
        .into_iter()
        .flat_map(u64::to_le_bytes)
        .fold(0xcbf2_9ce4_8422_2325, |h, b| {
            (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
        })
}

/// The seed of episode `i` of an evaluation with base seed `base` (splitmix64, so neighbouring
/// episodes are decorrelated and every policy sees the same list).
pub fn episode_seed(base: u64, i: u64) -> u64 {
    let mut z = base ^ i.wrapping_add(1).wrapping_mul(0x9E3779B97F4A7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sc() -> Scenario {
        Scenario::new(Config::default())
    }

    #[test]
    fn same_seed_same_episode_different_seeds_differ() {
        let sc = sc();
        let a = run_episode(&sc, 42, &mut Baseline);
        let b = run_episode(&sc, 42, &mut Baseline);
        assert_eq!(a, b);
        let hashes: std::collections::HashSet<u64> = (0..8)
            .map(|i| run_episode(&sc, episode_seed(7, i), &mut Baseline).hash)
            .collect();
        assert_eq!(hashes.len(), 8, "distinct seeds must give distinct episodes");
        // Clones evolve identically (the oracle's premise).
        let mut e1 = sc.episode(9);
        for _ in 0..20 {
            let a = e1.baseline_action();
            e1.step(a).unwrap();
        }
        let mut e2 = e1.clone();
        for _ in 0..20 {
            if e1.outcome().is_some() {
                break;
            }
            let (a1, a2) = (e1.baseline_action(), e2.baseline_action());
            assert_eq!(a1, a2);
            assert_eq!(e1.step(a1).unwrap(), e2.step(a2).unwrap());
        }
        assert_eq!(e1.hash(), e2.hash());
    }

    #[test]
    fn baseline_never_picks_a_flagged_candidate() {
        let sc = sc();
        let mut braked_all_flagged = 0;
        for i in 0..25 {
            let mut ep = sc.episode(episode_seed(3, i));
            while ep.outcome().is_none() {
                let plan = ep.plan();
                let a = plan.baseline_action;
                let brake = plan.brake_action();
                if a == brake {
                    assert!(
                        plan.candidates[..brake].iter().all(|c| c.collides),
                        "braked with a free candidate"
                    );
                    braked_all_flagged += 1;
                } else {
                    assert!(!plan.candidates[a].collides, "picked a flagged candidate");
                    // ... and it is the cheapest unflagged one.
                    let cheaper_free = plan
                        .by_cost
                        .iter()
                        .take_while(|&&i| i != a)
                        .any(|&i| !plan.candidates[i].collides);
                    assert!(!cheaper_free);
                }
                ep.step(a).unwrap();
            }
        }
        assert!(braked_all_flagged > 0, "the brake fallback was exercised");
    }

    #[test]
    fn action_map_is_fixed_and_documented() {
        let sc = sc();
        let mut ep = sc.episode(5);
        let plan = ep.plan().clone();
        assert_eq!(plan.candidates.len(), 8);
        for (i, c) in plan.candidates.iter().enumerate() {
            assert_eq!(c.index, i);
            if i < 7 {
                assert!(
                    (c.v_end * 3.6 - 5.0 * i as f64).abs() < 1e-9,
                    "action {i} ends at {} km/h",
                    c.v_end * 3.6
                );
                assert_eq!(c.d_end, 0.0);
                // The end state is met at T.
                let last = c.traj.points.last().unwrap();
                assert!((last.t - 6.0).abs() < 1e-9);
            }
        }
        assert!(plan.candidates[7].traj.is_brake());
        // Cheapest first is the fastest (k_p dominates the cost).
        assert_eq!(plan.by_cost[0], 6);
    }

    /// Braked to a stop, then pulses: 7 decisions of the 30 km/h candidate, 5 of braking, repeated.
    /// Each pulse lifts the ego above `stuck_speed` but never to `moving_speed`, so the stopped clock
    /// holds through the pulses and runs in between: the episode ends stuck. Without the hysteresis
    /// (`moving_speed = stuck_speed`) every pulse reset the clock and the same crawl, about 2 m in
    /// 38 s, lasted until the time limit.
    #[test]
    fn crawling_by_pulses_still_counts_as_stopped() {
        let run = |moving_speed: f64| {
            let mut cfg = Config::default();
            cfg.sim.moving_speed = moving_speed;
            cfg.validate().unwrap();
            let sc = Scenario::new(cfg);
            let mut ep = sc.episode(3);
            let brake = ep.n_actions() - 1;
            let (mut k, mut pulse_v) = (0u32, 0f64);
            loop {
                let pulse = k >= 20 && k % 12 < 7;
                let info = ep.step(if pulse { 6 } else { brake }).unwrap();
                k += 1;
                if k > 20 {
                    pulse_v = pulse_v.max(ep.world.ego.v);
                }
                if let Some(o) = info.outcome {
                    return (o, k, pulse_v);
                }
            }
        };
        let (o, k, v) = run(1.0);
        assert_eq!(o, Outcome::Stuck);
        assert!(v > 0.1 && v < 1.0, "pulses reach {v} m/s");
        assert!(k < 100, "stuck only after {k} decisions");
        let (o_old, k_old, _) = run(0.1);
        assert_eq!((o_old, k_old), (Outcome::Timeout, 400));
    }

    #[test]
    fn unknown_action_and_finished_episode_are_errors() {
        let sc = sc();
        let mut ep = sc.episode(1);
        let e = ep.step(8).unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown action 8: this configuration has 8 actions (0..=7)"
        );
        let r = run_episode(&sc, 1, &mut Baseline);
        let mut ep = sc.episode(1);
        for _ in 0..r.steps {
            let a = ep.baseline_action();
            ep.step(a).unwrap();
        }
        assert!(matches!(ep.step(0), Err(EpisodeError::Finished(_))));
    }

    #[test]
    fn observation_layout() {
        let sc = sc();
        let mut ep = sc.episode(11);
        let mut obs = Vec::new();
        ep.observation(&mut obs);
        assert_eq!(obs.len(), 19);
        assert!(obs.iter().all(|v| (0.0..=1.0).contains(v)));
        // Ego slot: x = +w/2 normalised by [-90, 90]; heading north so vx = 0 -> 0.5, cos ψ = 0 ->
        // 0.5, sin ψ = 1 -> 1; not stopped yet.
        assert!((obs[0] - (1.75 + 90.0) / 180.0).abs() < 1e-3);
        assert!((obs[2] - 0.5).abs() < 1e-3 && obs[3] > 0.5);
        assert!((obs[4] - 0.5).abs() < 1e-3 && (obs[5] - 1.0).abs() < 1e-3 && obs[6] == 0.0);
        // Without traffic every slot is the documented phantom.
        ep.world.npcs.clear();
        ep.observation(&mut obs);
        assert_eq!(&obs[7..11], &[0.0, (60.0 - 1.75) / 90.0, 0.5, 0.5]);
        assert_eq!(&obs[11..15], &[1.0, (60.0 + 1.75) / 90.0, 0.5, 0.5]);
        assert_eq!(&obs[11..15], &obs[15..19]);
        // Slot counts are configurable.
        let mut cfg = Config::default();
        cfg.obs.right_slots = 4;
        let sc2 = Scenario::new(cfg);
        sc2.episode(11).observation(&mut obs);
        assert_eq!(obs.len(), 27);
    }

    #[test]
    fn oracle_beats_baseline_on_fixed_seeds() {
        let sc = sc();
        let seeds: Vec<u64> = (0..40).map(|i| episode_seed(99, i)).collect();
        let succ = |p: &mut dyn Policy| {
            seeds
                .iter()
                .filter(|&&s| run_episode(&sc, s, p).outcome == Outcome::Success)
                .count()
        };
        let (b, o) = (succ(&mut Baseline), succ(&mut Oracle));
        assert!(o > b, "oracle {o} vs baseline {b} of 40");
        assert!(o >= 36, "oracle {o} of 40");
    }

    #[test]
    fn gap_rule_is_the_baseline_until_it_has_waited_and_then_does_better() {
        let sc = sc();
        let seeds: Vec<u64> = (0..100).map(|i| episode_seed(5, i)).collect();
        let never = GapRule {
            after: f64::INFINITY,
            ..GapRule::default()
        };
        for &s in &seeds[..10] {
            assert_eq!(
                run_episode(&sc, s, &mut never.clone()),
                run_episode(&sc, s, &mut Baseline)
            );
        }
        let succ = |p: &mut dyn Policy| {
            seeds
                .iter()
                .filter(|&&s| run_episode(&sc, s, p).outcome == Outcome::Success)
                .count()
        };
        let (b, g) = (succ(&mut Baseline), succ(&mut GapRule::default()));
        assert!(g > b, "gap rule {g} vs baseline {b} of 100");
    }

    fn cases_sc() -> Scenario {
        let mut cfg = Config::default();
        cfg.scenario.kind = crate::WorldKind::Cases;
        cfg.sim.decision_dt = 0.5;
        cfg.sim.substeps = 5;
        cfg.validate().unwrap();
        Scenario::new(cfg)
    }

    /// Same library, case index and actions: the same episode, bit for bit, from two scenarios.
    #[test]
    fn a_case_episode_is_a_pure_function_of_library_index_and_actions() {
        let (a, b) = (cases_sc(), cases_sc());
        assert_eq!(a.n_cases(), 1320);
        let drive = |sc: &Scenario, key: u64| {
            let mut ep = sc.episode(key);
            let mut k = 0usize;
            loop {
                // A fixed, non-trivial action sequence: the baseline, every third decision a lattice
                // candidate by index.
                let act = if k % 3 == 2 {
                    k % ep.n_actions()
                } else {
                    ep.baseline_action()
                };
                k += 1;
                if let Some(o) = ep.step(act).unwrap().outcome {
                    return (o, ep.steps, ep.hash());
                }
            }
        };
        let keys = [0u64, 15, 120, 777, 1319];
        for key in keys {
            assert_eq!(drive(&a, key), drive(&b, key), "case {key}");
            assert_eq!(run_episode(&a, key, &mut Baseline), run_episode(&b, key, &mut Baseline));
        }
        let hashes: std::collections::BTreeSet<u64> = keys.iter().map(|&k| drive(&a, k).2).collect();
        assert_eq!(hashes.len(), keys.len(), "different cases are different episodes");
        // The key cycles the interleaved order; the base seed plays no part.
        assert_eq!(a.episode_key(0, 3), a.episode_key(99, 3 + 1320));
    }

    /// The ego starts at rest `ego_start` m before the near lane's centre; each case vehicle stands
    /// where its offset puts it, in its lane, at its speed; nothing spawns.
    #[test]
    fn a_case_starts_where_the_library_says() {
        let sc = cases_sc();
        let w = sc.cfg.sim.lane_width;
        let ep = sc.episode(0);
        let e = &ep.world.ego;
        assert_eq!(e.v, 0.0);
        // (The reference path is a resampled spline: its arc length is the geometry's to ~1 cm.)
        assert!(
            (e.x - w / 2.0).abs() < 1e-3 && (e.y - (-w / 2.0 - 8.2)).abs() < 0.05,
            "{e:?}"
        );
        // Case 0: one car from the left, 45 m upstream; case 10: one from the right, 10 m past.
        let n = &ep.world.npcs;
        assert_eq!(n.len(), 1);
        assert!((n[0].x - (w / 2.0 - 45.0)).abs() < 0.05 && (n[0].y + w / 2.0).abs() < 0.05 && n[0].v == 0.0);
        let ep = sc.episode(10);
        let n = &ep.world.npcs[0];
        assert!((n.x - (w / 2.0 - 10.0)).abs() < 0.05 && (n.y - w / 2.0).abs() < 0.05);
        // A five-vehicle case keeps its five vehicles and spawns none while the ego waits.
        let mut ep = sc.episode(1319);
        assert_eq!(ep.world.npcs.len(), 5);
        let brake = ep.plan().candidates.last().unwrap().traj.clone();
        for _ in 0..8 {
            ep.world.advance(&brake, 10.0);
        }
        assert!(ep.world.npcs.len() <= 5 && ep.world.npcs.iter().all(|v| v.id < 5));
        assert!(ep.world.npcs.iter().all(|v| !v.driver.ignores_ego));
    }
}
