//! `eval deviations`: how well a stage's ensemble values the actions the baseline does *not* take.
//! Along seeded baseline-driven episodes, every `every` decisions the episode is copied once per
//! action; each copy takes that action and then follows the baseline to the end, and its discounted
//! return γ^(T−1−t)·R is a sample of Q^π_rb(s, a), the value of one deviation.
//!
//! Why: UBRL acts only where the heads prefer some a_rl to a_rb, so what matters is the ensemble's
//! error on deviations, which `eval calibrate` (the action taken only) cannot see. The copies share
//! the episode's random stream, so for a = a_rb the sample is the episode's own return, exactly; the
//! tests check it. Grouping by whether the baseline brakes separates the states where deviating means
//! going on against the planner's collision check.

use algo::qtable::mean_var;
use algo::stage::Stage;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use sim::{Episode, Scenario};
use std::path::Path;

/// One sampled state: the heads' mean Q and the sampled return of every action.
#[derive(Clone, Debug, PartialEq)]
pub struct StateSample {
    pub seed: u64,
    pub step: u32,
    pub a_rb: usize,
    /// The baseline's action is the brake trajectory (it found every candidate colliding).
    pub brakes: bool,
    /// The observation's stopped share (how much of `stuck_time` the ego has been stopped).
    pub stopped: f32,
    pub q: Vec<f32>,
    pub g: Vec<f32>,
    /// The return the baseline episode itself realised from this decision on.
    pub realised: f32,
}

/// Predicted against sampled value over one group of (state, action) pairs.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Group {
    pub name: String,
    pub pairs: usize,
    pub mean_q: f64,
    pub mean_return: f64,
    /// mean(Q − G).
    pub bias: f64,
    /// Pearson correlation of Q and G (0 when either is constant).
    pub corr: f64,
}

impl Group {
    fn from_pairs(name: &str, pairs: &[(f32, f32)]) -> Group {
        let (mean_q, mean_return, corr) = crate::stats::mean_corr(pairs);
        Group {
            name: name.into(),
            pairs: pairs.len(),
            mean_q,
            mean_return,
            bias: mean_q - mean_return,
            corr,
        }
    }
}

/// The whole measurement at one stage.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Deviations {
    pub stage: String,
    pub frames: u64,
    pub episodes: usize,
    pub base_seed: u64,
    pub every: u32,
    pub states: usize,
    /// The baseline's own action where it goes and where it brakes; the other actions where the
    /// baseline goes and where it brakes (these four split every pair); and the other actions where
    /// it brakes after the ego has been stopped for more than half of `stuck_time`.
    pub groups: Vec<Group>,
    /// States where the heads' mean Q ranks some other action above a_rb.
    pub q_prefers_deviation: usize,
    /// Of those, how often the preferred action's sampled return is above, equal to and below a_rb's.
    pub truly_better: usize,
    pub equal: usize,
    pub truly_worse: usize,
    /// Mean sampled G(a_preferred) − G(a_rb) over those states.
    pub mean_gain: f64,
}

/// The discounted return of `ep` from here when it takes `first` and then the baseline.
fn deviate(ep: &Episode, first: usize, gamma: f32) -> f32 {
    let mut c = ep.clone();
    c.step(first).expect("actions come from the episode's own action space");
    let mut after = 0;
    while c.outcome().is_none() {
        let a = c.baseline_action();
        c.step(a).expect("the baseline's action is valid");
        after += 1;
    }
    c.outcome().map_or(0.0, |o| o.reward()) * gamma.powi(after)
}

/// Drive episode `seed` with the baseline, sampling every `every`-th decision.
pub fn sample_episode(sc: &Scenario, stage: &Stage, seed: u64, every: u32) -> Vec<StateSample> {
    let gamma = stage.meta.run.train.gamma;
    let mut ep = sc.episode(seed);
    let n_act = ep.n_actions();
    let mut obs = Vec::new();
    let mut out = Vec::new();
    while ep.outcome().is_none() {
        let a_rb = ep.baseline_action();
        if ep.steps.is_multiple_of(every) {
            let brakes = a_rb == ep.plan().brake_action();
            ep.observation(&mut obs);
            let q = stage.net.q(&obs).expect("network shapes match the scenario");
            out.push(StateSample {
                seed,
                step: ep.steps,
                a_rb,
                brakes,
                stopped: obs[sim::config::EGO_DIMS - 1],
                q: (0..n_act).map(|a| mean_var(&q, a).0).collect(),
                g: (0..n_act).map(|a| deviate(&ep, a, gamma)).collect(),
                realised: 0.0,
            });
        }
        ep.step(a_rb).expect("the baseline's action is valid");
    }
    let (r, t_end) = (ep.outcome().map_or(0.0, |o| o.reward()), ep.steps);
    for s in &mut out {
        s.realised = r * gamma.powi((t_end - 1 - s.step) as i32);
    }
    out
}

/// Summarise sampled states.
pub fn summarise(
    stage: &str,
    frames: u64,
    base_seed: u64,
    every: u32,
    episodes: usize,
    s: &[StateSample],
) -> Deviations {
    let pairs = |keep: &dyn Fn(&StateSample, usize) -> bool| -> Vec<(f32, f32)> {
        s.iter()
            .flat_map(|x| {
                (0..x.q.len())
                    .filter(move |&a| keep(x, a))
                    .map(move |a| (x.q[a], x.g[a]))
            })
            .collect()
    };
    let groups = vec![
        Group::from_pairs(
            "baseline's action, baseline goes",
            &pairs(&|x, a| a == x.a_rb && !x.brakes),
        ),
        Group::from_pairs(
            "baseline's action, baseline brakes",
            &pairs(&|x, a| a == x.a_rb && x.brakes),
        ),
        Group::from_pairs("other actions, baseline goes", &pairs(&|x, a| a != x.a_rb && !x.brakes)),
        Group::from_pairs(
            "other actions, baseline brakes",
            &pairs(&|x, a| a != x.a_rb && x.brakes),
        ),
        Group::from_pairs(
            "other actions, brakes, stopped > half",
            &pairs(&|x, a| a != x.a_rb && x.brakes && x.stopped > 0.5),
        ),
    ];
    let (mut pref, mut better, mut equal, mut worse, mut gain) = (0, 0, 0, 0, 0.0);
    for x in s {
        // Ties to the lower index, as the DRL policy breaks them.
        let best = algo::qtable::argmax(&x.q);
        if best != x.a_rb && x.q[best] > x.q[x.a_rb] {
            pref += 1;
            let d = x.g[best] - x.g[x.a_rb];
            gain += d as f64;
            match d.partial_cmp(&0.0) {
                Some(std::cmp::Ordering::Greater) => better += 1,
                Some(std::cmp::Ordering::Less) => worse += 1,
                _ => equal += 1,
            }
        }
    }
    Deviations {
        stage: stage.into(),
        frames,
        episodes,
        base_seed,
        every,
        states: s.len(),
        groups,
        q_prefers_deviation: pref,
        truly_better: better,
        equal,
        truly_worse: worse,
        mean_gain: gain / pref.max(1) as f64,
    }
}

/// Measure one stage folder over `episodes` seeded baseline episodes on `threads` workers.
pub fn deviations(
    dir: &Path,
    episodes: usize,
    base_seed: u64,
    every: u32,
    threads: usize,
    on_done: impl Fn() + Sync,
) -> Result<Deviations> {
    if every == 0 {
        anyhow::bail!("--every must be at least 1 decision");
    }
    let (name, stage) = crate::load_stage(dir)?;
    let sc = Scenario::new(stage.meta.scenario.clone());
    let per_episode = crate::par_indexed(
        episodes,
        threads,
        || (),
        |_, i| sample_episode(&sc, &stage, sc.episode_key(base_seed, i as u64), every),
        on_done,
    );
    let samples: Vec<StateSample> = per_episode.into_iter().flatten().collect();
    Ok(summarise(
        &name,
        stage.meta.frames,
        base_seed,
        every,
        episodes,
        &samples,
    ))
}

impl Deviations {
    pub fn render(&self) -> String {
        let mut s = format!(
            "stage {} ({} frames): {} states from {} baseline episodes, every {} decisions\n\
             group                                    pairs   mean Q  mean G    bias   corr\n",
            self.stage, self.frames, self.states, self.episodes, self.every
        );
        for g in &self.groups {
            s += &format!(
                "{:<40} {:>6}   {:.3}   {:.3}  {:+.3}  {:5.2}\n",
                g.name, g.pairs, g.mean_q, g.mean_return, g.bias, g.corr
            );
        }
        s += &format!(
            "mean Q prefers a deviation at {} of {} states; its sampled return is higher at {}, equal at {}, \
             lower at {} (mean gain {:+.4})\n",
            self.q_prefers_deviation, self.states, self.truly_better, self.equal, self.truly_worse, self.mean_gain
        );
        s
    }

    pub fn csv(&self) -> String {
        let mut s = String::from("stage,frames,group,pairs,mean_q,mean_return,bias,corr\n");
        for g in &self.groups {
            s += &format!(
                "{},{},{},{},{:.4},{:.4},{:.4},{:.4}\n",
                self.stage, self.frames, g.name, g.pairs, g.mean_q, g.mean_return, g.bias, g.corr
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use algo::config::RunConfig;
    use algo::counts::{CountConfig, TrainCounts};
    use algo::net::Ensemble;
    use algo::train::Learner;

    fn stage() -> Stage {
        let sc = sim::Config::default();
        let run = RunConfig::default();
        let net = Ensemble::new(run.net_config(&sc), run.train, 3).unwrap();
        let counts = TrainCounts::new(CountConfig::default(), sc.obs_dim()).unwrap();
        let learner = Learner::new(net, counts);
        Stage {
            meta: learner.stage_meta(0, 0, 0.0, 0.0, &run, &sc),
            net: learner.net,
            counts: learner.counts,
            counted: Default::default(),
        }
    }

    #[test]
    fn the_baseline_copy_is_the_episode_itself() {
        let st = stage();
        let sc = Scenario::new(st.meta.scenario.clone());
        let mut states = 0;
        for i in 0..6 {
            let s = sample_episode(&sc, &st, sim::episode_seed(9, i), 7);
            for x in &s {
                assert_eq!(x.step % 7, 0);
                // Exactly equal: the copy replays the same actions on the same random stream.
                assert_eq!(x.g[x.a_rb], x.realised, "seed {} step {}", x.seed, x.step);
                assert!(x.g.iter().all(|g| (0.0..=1.0).contains(g)));
                assert_eq!((x.q.len(), x.g.len()), (sc.cfg.n_actions(), sc.cfg.n_actions()));
            }
            states += s.len();
        }
        assert!(states > 20, "{states}");
    }

    #[test]
    fn summary_groups_and_preferences() {
        let x = |a_rb, brakes, stopped, q: &[f32], g: &[f32]| StateSample {
            seed: 0,
            step: 0,
            a_rb,
            brakes,
            stopped,
            q: q.to_vec(),
            g: g.to_vec(),
            realised: g[a_rb],
        };
        let s = vec![
            // Q prefers action 1 over a_rb = 0 and it truly gains 0.5.
            x(0, false, 0.0, &[0.2, 0.6, 0.1], &[0.4, 0.9, 0.0]),
            // Q prefers 0 over a_rb = 2 (the brake), wrongly.
            x(2, true, 0.8, &[0.7, 0.1, 0.3], &[0.0, 0.0, 0.5]),
            // Q prefers the baseline's action: not counted.
            x(1, false, 0.0, &[0.1, 0.9, 0.2], &[0.1, 0.9, 0.2]),
        ];
        let d = summarise("t", 0, 0, 1, 3, &s);
        let pairs: Vec<usize> = d.groups.iter().map(|g| g.pairs).collect();
        assert_eq!(pairs, vec![2, 1, 4, 2, 2]);
        assert!((d.groups[0].mean_return - (0.4 + 0.9) / 2.0).abs() < 1e-6);
        assert!((d.groups[1].mean_q - 0.3).abs() < 1e-6);
        assert_eq!(
            (d.q_prefers_deviation, d.truly_better, d.equal, d.truly_worse),
            (2, 1, 0, 1)
        );
        assert!((d.mean_gain - 0.0).abs() < 1e-6, "{}", d.mean_gain);
        assert!((d.groups[3].bias - ((0.7 - 0.0) + (0.1 - 0.0)) / 2.0).abs() < 1e-6);
    }
}
