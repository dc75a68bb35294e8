//! UBRL under several parameter sets on the same seeded episodes, paying only for the trajectories
//! that differ: one episode is stepped once while every parameter set decides the same action, and
//! forks (a clone of the episode) where they part. A threshold sweep's values mostly agree, so the
//! planning, inference and simulation of the shared steps are done once instead of once per value.
//!
//! **Invariant**: each parameter set gets, episode by episode, the summaries and decision counts
//! [`crate::stages::run_ubrl`] gives it alone (`forked_runs_equal_separate_runs`): the decision
//! rule reads only the state, the network's Q-values (the same bits in any batch) and the counts,
//! and a cloned episode continues exactly as the original would.

use algo::counts::TrainCounts;
use algo::net::Ensemble;
use algo::policy::decide_at;
use algo::ubrl::UbrlParams;
use sim::{Episode, EpisodeSummary, Scenario};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// One parameter set's share of a forked run.
#[derive(Clone, Debug, Default)]
pub struct Member {
    /// Summaries in episode order.
    pub episodes: Vec<EpisodeSummary>,
    pub decisions: u64,
    pub rl_decisions: u64,
    /// Decisions where N_t(s, π_rb(s)) reached this set's n_thres.
    pub rb_counted: u64,
}

impl Member {
    /// (share of decisions the RL branch took, share whose baseline pair was counted enough), as
    /// `UbrlStats` reports them.
    pub fn shares(&self) -> (f64, f64) {
        let n = self.decisions.max(1) as f64;
        (self.rl_decisions as f64 / n, self.rb_counted as f64 / n)
    }
}

/// What a forked run gives: every parameter set's share, and how many trajectories it stepped.
#[derive(Clone, Debug)]
pub struct Forked {
    pub members: Vec<Member>,
    /// Trajectories stepped to their end (`episodes` when every set agreed everywhere, up to
    /// `episodes × sets`).
    pub trajectories: usize,
}

/// One trajectory in flight: its episode index, state, and the parameter sets following it.
struct Branch {
    id: usize,
    ep: Episode,
    sets: Vec<usize>,
}

/// Counts per parameter set, summed over a worker's decisions.
type Tally = Vec<[u64; 3]>;

/// UBRL with each of `params` on `episodes` seeded episodes (as `run_lockstep` seeds them), on
/// `threads` workers, each keeping about `slots` trajectories in lockstep. `on_done(k)` after a
/// trajectory ends, with the number of sets that followed it.
#[allow(clippy::too_many_arguments)]
pub fn run_ubrl_forked(
    sc: &Scenario,
    (net, counts): (&Ensemble, &TrainCounts),
    params: &[UbrlParams],
    base_seed: u64,
    episodes: usize,
    threads: usize,
    slots: usize,
    on_done: impl Fn(usize) + Sync,
) -> Forked {
    let k = params.len();
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Vec<Option<EpisodeSummary>>>> = Mutex::new(vec![vec![None; episodes]; k]);
    let totals: Mutex<(Tally, usize)> = Mutex::new((vec![[0; 3]; k], 0));
    let start = |i: usize| {
        (i < episodes).then(|| Branch {
            id: i,
            ep: sc.episode(sc.episode_key(base_seed, i as u64)),
            sets: (0..k).collect(),
        })
    };
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                crate::worker_priority();
                let (mut tally, mut ended) = (vec![[0u64; 3]; k], 0usize);
                let mut live: Vec<Branch> = Vec::new();
                let (mut obs, mut rows) = (Vec::new(), Vec::new());
                loop {
                    // Top up with new episodes while forks leave room.
                    while live.len() < slots.max(1) {
                        match start(next.fetch_add(1, Ordering::Relaxed)) {
                            Some(b) => live.push(b),
                            None => break,
                        }
                    }
                    if live.is_empty() {
                        break;
                    }
                    let mut actions =
                        decide_and_fork((net, counts), params, &mut live, &mut obs, &mut rows, &mut tally);
                    let mut i = 0;
                    while i < live.len() {
                        let info = live[i].ep.step(actions[i]).expect("policies return valid actions");
                        let Some(outcome) = info.outcome else {
                            i += 1;
                            continue;
                        };
                        let b = live.swap_remove(i);
                        actions.swap_remove(i);
                        let summary = b.ep.summary(outcome);
                        let mut o = out.lock().unwrap();
                        for &m in &b.sets {
                            o[m][b.id] = Some(summary);
                        }
                        drop(o);
                        ended += 1;
                        on_done(b.sets.len());
                    }
                }
                let mut t = totals.lock().unwrap();
                for (acc, w) in t.0.iter_mut().zip(&tally) {
                    (0..3).for_each(|j| acc[j] += w[j]);
                }
                t.1 += ended;
            });
        }
    });
    let (tally, trajectories) = totals.into_inner().unwrap();
    let members = out
        .into_inner()
        .unwrap()
        .into_iter()
        .zip(tally)
        .map(|(eps, [d, rl, rb])| Member {
            episodes: eps.into_iter().map(|e| e.expect("every episode ran")).collect(),
            decisions: d,
            rl_decisions: rl,
            rb_counted: rb,
        })
        .collect();
    Forked { members, trajectories }
}

/// Every branch's decision under each of its sets (one inference for all branches), counted in
/// `tally`; a branch whose sets disagree forks, one branch per action. Returns each branch's
/// action, forks included (appended at the end, as their branches are).
fn decide_and_fork(
    (net, counts): (&Ensemble, &TrainCounts),
    params: &[UbrlParams],
    live: &mut Vec<Branch>,
    obs: &mut Vec<f32>,
    rows: &mut Vec<f32>,
    tally: &mut Tally,
) -> Vec<usize> {
    rows.clear();
    for b in live.iter() {
        b.ep.observation(obs);
        rows.extend_from_slice(obs);
    }
    let q = net.q_rows(rows).expect("network shapes match the scenario");
    let d0 = rows.len() / live.len();
    let (mut actions, mut forks) = (Vec::with_capacity(live.len()), Vec::new());
    for (i, b) in live.iter_mut().enumerate() {
        let x = &rows[i * d0..(i + 1) * d0];
        let plan = b.ep.plan();
        // Sets grouped by the action they take, in the order the first of each decides it.
        let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
        for &m in &b.sets {
            let d = decide_at(plan, &q[i], x, counts, &params[m]);
            tally[m][0] += 1;
            tally[m][1] += d.used_rl() as u64;
            tally[m][2] += (d.n_rb >= params[m].n_thres) as u64;
            match groups.iter_mut().find(|g| g.0 == d.action) {
                Some(g) => g.1.push(m),
                None => groups.push((d.action, vec![m])),
            }
        }
        let mut groups = groups.into_iter();
        let (a, sets) = groups.next().expect("a branch has at least one set");
        for (a2, sets2) in groups {
            forks.push((
                Branch {
                    id: b.id,
                    ep: b.ep.clone(),
                    sets: sets2,
                },
                a2,
            ));
        }
        b.sets = sets;
        actions.push(a);
    }
    for (b, a) in forks {
        live.push(b);
        actions.push(a);
    }
    actions
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run_lockstep;
    use algo::counts::CountConfig;
    use algo::net::TrainConfig;
    use algo::policy::{Ubrl, UbrlStats};
    use rand::{Rng, SeedableRng};

    /// Every parameter set's episodes and decision shares from one forked run are those of its own
    /// run, episode by episode, and the run both shared steps and forked.
    #[test]
    fn forked_runs_equal_separate_runs() {
        let mut cfg = sim::Config::default();
        cfg.scenario.kind = sim::WorldKind::Cases;
        (cfg.sim.decision_dt, cfg.sim.substeps) = (0.5, 5);
        let sc = Scenario::new(cfg.clone());
        let net_cfg = algo::config::RunConfig {
            hidden: 32,
            ..Default::default()
        }
        .net_config(&cfg);
        let net = Ensemble::new(net_cfg, TrainConfig::default(), 11).unwrap();
        // Counts over the baseline's states, so n_thres decides somewhere.
        let mut counts = TrainCounts::new(CountConfig::default(), cfg.obs_dim()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut obs = Vec::new();
        for i in 0..12 {
            let mut ep = sc.episode(sc.episode_key(0, i));
            loop {
                ep.observation(&mut obs);
                for _ in 0..rng.gen_range(0..8) {
                    counts.record(&obs, rng.gen_range(0..net_cfg.n_actions));
                }
                let a = ep.baseline_action();
                if ep.step(a).unwrap().outcome.is_some() {
                    break;
                }
            }
        }
        let p = |p_thres, n_thres| UbrlParams {
            p_thres,
            n_thres,
            ..Default::default()
        };
        let params = [p(0.0, 0), p(0.5, 0), p(0.8, 0), p(0.0, 3), p(0.5, 3), p(1.0, 0)];
        let (episodes, threads) = (16, 2);
        let f = run_ubrl_forked(&sc, (&net, &counts), &params, 0, episodes, threads, 4, |_| {});
        for (m, par) in f.members.iter().zip(&params) {
            let stats = UbrlStats::default();
            let alone = run_lockstep(
                &sc,
                0,
                episodes,
                threads,
                4,
                || {
                    let mut u = Ubrl::new(&net, &counts, *par);
                    u.stats = Some(&stats);
                    u
                },
                || {},
            );
            assert_eq!(m.episodes, alone, "{par:?}");
            assert_eq!(m.shares(), (stats.rl_share(), stats.rb_counted_share()), "{par:?}");
        }
        let distinct: std::collections::HashSet<Vec<u64>> = f
            .members
            .iter()
            .map(|m| m.episodes.iter().map(|e| e.hash).collect())
            .collect();
        assert!(distinct.len() > 2, "the sets drive different episodes");
        assert!(
            f.trajectories > episodes && f.trajectories < episodes * params.len(),
            "{} trajectories for {episodes} episodes and {} sets",
            f.trajectories,
            params.len()
        );
    }
}
