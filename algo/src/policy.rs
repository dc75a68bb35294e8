//! Learned driving policies over an `sim::Episode`: the paper's DRL comparison (argmax of the mean
//! Q) and UBRL (the vote, bounded by the baseline). Both record every decision for reports.

use crate::counts::TrainCounts;
use crate::net::Ensemble;
use crate::ubrl::{decide_guarded, drl_action, Decision, UbrlParams};
use sim::planner::PlanSet;
use sim::{BatchPolicy, Episode, Policy};

/// UBRL at a planned state: a_rb and the planner guard's verdicts come from `plan`, the counts
/// from the stage. The one place every evaluator (eval, render, flips) turns an episode's state into
/// a [`Decision`].
pub fn decide_at(plan: &PlanSet, q: &[Vec<f32>], obs: &[f32], counts: &TrainCounts, p: &UbrlParams) -> Decision {
    decide_guarded(
        q,
        plan.baseline_action,
        |a| counts.count(obs, a),
        |a| plan.candidates[a].collides,
        p,
    )
}

/// Argmax over actions of the heads' mean Q.
pub struct Drl<'a> {
    pub net: &'a Ensemble,
    obs: Vec<f32>,
    rows: Vec<f32>,
}

impl<'a> Drl<'a> {
    pub fn new(net: &'a Ensemble) -> Drl<'a> {
        Drl {
            net,
            obs: Vec::new(),
            rows: Vec::new(),
        }
    }
}

impl Policy for Drl<'_> {
    fn act(&mut self, ep: &mut Episode) -> usize {
        ep.observation(&mut self.obs);
        let q = self.net.q(&self.obs).expect("network shapes match the scenario");
        drl_action(&q)
    }
}

/// Every episode's observation, row after row (the input of one `q_rows` call).
pub fn gather(eps: &[Episode], obs: &mut Vec<f32>, rows: &mut Vec<f32>) {
    rows.clear();
    for ep in eps {
        ep.observation(obs);
        rows.extend_from_slice(obs);
    }
}

impl BatchPolicy for Drl<'_> {
    fn act_batch(&mut self, eps: &mut [Episode], actions: &mut Vec<usize>) {
        actions.clear();
        if eps.is_empty() {
            return;
        }
        gather(eps, &mut self.obs, &mut self.rows);
        let q = self.net.q_rows(&self.rows).expect("network shapes match the scenario");
        actions.extend(q.iter().map(|q| drl_action(q)));
    }
}

/// Decision counters shared by the copies of a policy running on several threads.
#[derive(Debug, Default)]
pub struct UbrlStats {
    pub decisions: std::sync::atomic::AtomicU64,
    pub rl_decisions: std::sync::atomic::AtomicU64,
    /// Decisions where N_t(s, π_rb(s)) reached n_thres (if this share is tiny the bound never lets
    /// RL act, whatever the ensemble says).
    pub rb_counted: std::sync::atomic::AtomicU64,
}

impl UbrlStats {
    /// Share of decisions where the RL action was used.
    pub fn rl_share(&self) -> f64 {
        use std::sync::atomic::Ordering::Relaxed;
        self.rl_decisions.load(Relaxed) as f64 / self.decisions.load(Relaxed).max(1) as f64
    }

    /// Share of decisions whose baseline pair had been trained at least n_thres times.
    pub fn rb_counted_share(&self) -> f64 {
        use std::sync::atomic::Ordering::Relaxed;
        self.rb_counted.load(Relaxed) as f64 / self.decisions.load(Relaxed).max(1) as f64
    }
}

/// The uncertainty-bound policy; counts how often the RL branch acted.
pub struct Ubrl<'a> {
    pub net: &'a Ensemble,
    pub counts: &'a TrainCounts,
    pub params: UbrlParams,
    pub stats: Option<&'a UbrlStats>,
    pub decisions: u64,
    pub rl_decisions: u64,
    pub last: Option<Decision>,
    obs: Vec<f32>,
    rows: Vec<f32>,
}

impl<'a> Ubrl<'a> {
    pub fn new(net: &'a Ensemble, counts: &'a TrainCounts, params: UbrlParams) -> Ubrl<'a> {
        Ubrl {
            net,
            counts,
            params,
            stats: None,
            decisions: 0,
            rl_decisions: 0,
            last: None,
            obs: Vec::new(),
            rows: Vec::new(),
        }
    }
}

impl Ubrl<'_> {
    /// The decision at one state (its plan supplies a_rb and the guard's verdicts), counted.
    fn decide_counted(&mut self, q: &[Vec<f32>], obs: &[f32], plan: &PlanSet) -> usize {
        let d = decide_at(plan, q, obs, self.counts, &self.params);
        self.decisions += 1;
        self.rl_decisions += d.used_rl() as u64;
        if let Some(s) = self.stats {
            use std::sync::atomic::Ordering::Relaxed;
            s.decisions.fetch_add(1, Relaxed);
            s.rl_decisions.fetch_add(d.used_rl() as u64, Relaxed);
            s.rb_counted.fetch_add((d.n_rb >= self.params.n_thres) as u64, Relaxed);
        }
        self.last = Some(d);
        d.action
    }
}

impl Policy for Ubrl<'_> {
    fn act(&mut self, ep: &mut Episode) -> usize {
        let mut obs = std::mem::take(&mut self.obs);
        ep.observation(&mut obs);
        let q = self.net.q(&obs).expect("network shapes match the scenario");
        let a = self.decide_counted(&q, &obs, ep.plan());
        self.obs = obs;
        a
    }
}

impl BatchPolicy for Ubrl<'_> {
    /// `last` holds the decision for the last episode of the batch.
    fn act_batch(&mut self, eps: &mut [Episode], actions: &mut Vec<usize>) {
        actions.clear();
        if eps.is_empty() {
            return;
        }
        let mut rows = std::mem::take(&mut self.rows);
        gather(eps, &mut self.obs, &mut rows);
        let q = self.net.q_rows(&rows).expect("network shapes match the scenario");
        let d0 = rows.len() / eps.len();
        for (i, q) in q.iter().enumerate() {
            let a = self.decide_counted(q, &rows[i * d0..(i + 1) * d0], eps[i].plan());
            actions.push(a);
        }
        self.rows = rows;
    }
}
