//! `eval calibrate`: how well each stage's ensemble predicts what actually happens. Along seeded
//! episodes driven by the baseline (and by DRL) it records the heads' mean Q of the action taken
//! and compares it with the discounted return that followed, γ^(T−1−t)·R, state by state.
//!
//! Why: every rule of the method (the vote, the mean-Q test, the exploration gate) trusts the
//! ensemble. A network whose Q(s, π_rb(s)) sits near 1 everywhere while the baseline succeeds two
//! times in three has learned nothing the rules can use, whatever its heads agree on. For the
//! baseline's own actions the return is an unbiased sample of Q^π_rb; with the `double` target the
//! ensemble estimates Q*, which should be at least that, so a small positive bias is expected there
//! and a bias near 1 − mean return is a runaway.

use crate::memo::{self, EpisodeStates, StageId};
use crate::{run_lockstep, LOCKSTEP_SLOTS};
use algo::net::Ensemble;
use algo::stage::Stage;
use algo::ubrl::{drl_action, mean_var};
use anyhow::Result;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use sim::{BatchPolicy, Episode, Outcome};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

/// Reliability bins: Q in [k/10, (k+1)/10), the last one closed.
pub const BINS: usize = 10;

/// Which policy drives the episodes whose states are scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Driver {
    Baseline,
    Drl,
}

impl Driver {
    pub fn name(self) -> &'static str {
        match self {
            Driver::Baseline => "baseline",
            Driver::Drl => "drl",
        }
    }
}

/// One reliability bin.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Bin {
    pub lo: f64,
    pub hi: f64,
    pub states: usize,
    pub mean_q: f64,
    pub mean_return: f64,
}

/// Predicted against realised value over one policy's episodes at one stage.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Calibration {
    pub policy: Driver,
    pub episodes: usize,
    pub success_rate: f64,
    pub states: usize,
    pub mean_q: f64,
    pub mean_return: f64,
    /// mean(Q − G).
    pub bias: f64,
    pub rmse: f64,
    /// Pearson correlation of Q and G over states (0 when either is constant).
    pub corr: f64,
    /// Q(s0, a) at the first decision against the success rate: the value of the whole task.
    pub mean_q_first: f64,
    pub bins: Vec<Bin>,
}

impl Calibration {
    /// From (mean Q of the action taken, discounted return that followed) per state, and episode
    /// outcomes (`first` holds each episode's first-decision Q).
    pub fn from_pairs(policy: Driver, pairs: &[(f32, f32)], first: &[f32], successes: usize) -> Calibration {
        let n = pairs.len().max(1) as f64;
        let (mq, mg, corr) = crate::stats::mean_corr(pairs);
        let se: f64 = pairs.iter().map(|&(q, g)| (q as f64 - g as f64).powi(2)).sum();
        let mut bins: Vec<Bin> = (0..BINS)
            .map(|k| Bin {
                lo: k as f64 / BINS as f64,
                hi: (k + 1) as f64 / BINS as f64,
                ..Default::default()
            })
            .collect();
        for &(q, g) in pairs {
            let k = ((q as f64 * BINS as f64).floor().max(0.0) as usize).min(BINS - 1);
            bins[k].states += 1;
            bins[k].mean_q += q as f64;
            bins[k].mean_return += g as f64;
        }
        for b in &mut bins {
            if b.states > 0 {
                b.mean_q /= b.states as f64;
                b.mean_return /= b.states as f64;
            }
        }
        let episodes = first.len();
        Calibration {
            policy,
            episodes,
            success_rate: successes as f64 / episodes.max(1) as f64,
            states: pairs.len(),
            mean_q: mq,
            mean_return: mg,
            bias: mq - mg,
            rmse: (se / n).sqrt(),
            corr,
            mean_q_first: first.iter().map(|&q| q as f64).sum::<f64>() / episodes.max(1) as f64,
            bins,
        }
    }
}

/// Drives with the baseline or DRL and keeps, per episode seed, the mean Q of every action taken.
struct Recorder<'a> {
    net: &'a Ensemble,
    driver: Driver,
    rows: Vec<f32>,
    obs: Vec<f32>,
    log: HashMap<u64, Vec<f32>>,
    sink: &'a Mutex<HashMap<u64, Vec<f32>>>,
}

impl BatchPolicy for Recorder<'_> {
    fn act_batch(&mut self, eps: &mut [Episode], actions: &mut Vec<usize>) {
        actions.clear();
        if eps.is_empty() {
            return;
        }
        algo::policy::gather(eps, &mut self.obs, &mut self.rows);
        let q = self.net.q_rows(&self.rows).expect("network shapes match the scenario");
        for (ep, q) in eps.iter_mut().zip(&q) {
            let a = match self.driver {
                Driver::Baseline => ep.baseline_action(),
                Driver::Drl => drl_action(q),
            };
            let log = self.log.entry(ep.seed).or_default();
            // A new episode that reuses a seed (never in one evaluation) would start over.
            if ep.steps == 0 {
                log.clear();
            }
            log.push(mean_var(q, a).0);
            actions.push(a);
        }
    }
}

impl Drop for Recorder<'_> {
    fn drop(&mut self) {
        self.sink.lock().unwrap().extend(self.log.drain());
    }
}

/// `episodes` seeded episodes driven by `driver` with `net`'s Q-values (DRL: exactly the `Drl`
/// policy's episodes), and per episode, in episode order, the heads' mean Q of each action taken.
pub fn run_recorded(
    sc: &sim::Scenario,
    net: &Ensemble,
    driver: Driver,
    seed: u64,
    (episodes, threads): (usize, usize),
    on_done: impl Fn() + Sync,
) -> (Vec<sim::EpisodeSummary>, Vec<Vec<f32>>) {
    let sink = Mutex::new(HashMap::new());
    let results = run_lockstep(
        sc,
        seed,
        episodes,
        threads,
        LOCKSTEP_SLOTS,
        || Recorder {
            net,
            driver,
            rows: Vec::new(),
            obs: Vec::new(),
            log: HashMap::new(),
            sink: &sink,
        },
        on_done,
    );
    let mut logs = sink.into_inner().unwrap();
    let q = results
        .iter()
        .map(|r| logs.remove(&r.seed).unwrap_or_default())
        .collect();
    (results, q)
}

/// Score one stage's ensemble along `episodes` seeded episodes driven by `driver`. DRL's episodes
/// come from `memo` when this process has run them (the `stages` step records them), named by the
/// stage's `id`.
pub fn calibrate_stage(
    (stage, id): (&Stage, Option<&StageId>),
    driver: Driver,
    episodes: usize,
    seed: u64,
    threads: usize,
    on_done: impl Fn() + Sync,
) -> Calibration {
    let sc = sim::Scenario::new(stage.meta.scenario.clone());
    let sid = memo::ScenarioId::of(&sc.cfg);
    let policy = match (driver, id) {
        (Driver::Drl, Some(id)) => Some(memo::Policy::Drl(id.clone())),
        (Driver::Baseline, _) => Some(memo::Policy::Baseline),
        (Driver::Drl, None) => None,
    };
    let remembered = policy.and_then(|p| memo::get(&memo::Key::new(sid, p, episodes, seed)));
    let gamma = stage.meta.run.train.gamma;
    match remembered
        .as_deref()
        .and_then(|r| r.trace.as_ref().map(|t| (&r.episodes, t)))
    {
        Some((eps, memo::Trace::QTaken(q))) => score(driver, gamma, eps, q),
        Some((eps, memo::Trace::States(states))) => score(driver, gamma, eps, &q_along(&stage.net, states, threads)),
        None => {
            let (eps, q) = run_recorded(&sc, &stage.net, driver, seed, (episodes, threads), on_done);
            score(driver, gamma, &eps, &q)
        }
    }
}

/// The heads' mean Q of each recorded action at its recorded observation, episode by episode
/// (a row's Q-values are the same bits in any batch, so this is what a run would have logged).
fn q_along(net: &Ensemble, states: &[EpisodeStates], threads: usize) -> Vec<Vec<f32>> {
    crate::par_indexed(
        states.len(),
        threads,
        || (),
        |_, i| {
            let (obs, actions) = &states[i];
            let q = net.q_rows(obs).expect("network shapes match the scenario");
            q.iter().zip(actions).map(|(q, &a)| mean_var(q, a as usize).0).collect()
        },
        || {},
    )
}

/// The baseline's `episodes` seeded episodes (exactly `sim::Baseline`'s), and per episode, in
/// episode order, each decision's observation and action.
pub fn run_baseline_logged(
    sc: &sim::Scenario,
    seed: u64,
    (episodes, threads): (usize, usize),
    on_done: impl Fn() + Sync,
) -> (Vec<sim::EpisodeSummary>, Vec<EpisodeStates>) {
    let sink = Mutex::new(HashMap::new());
    let results = crate::run_parallel(
        sc,
        seed,
        episodes,
        threads,
        || StateLog {
            obs: Vec::new(),
            log: HashMap::new(),
            sink: &sink,
        },
        on_done,
    );
    let mut logs = sink.into_inner().unwrap();
    let states = results
        .iter()
        .map(|r| logs.remove(&r.seed).unwrap_or_default())
        .collect();
    (results, states)
}

/// The baseline, keeping per episode seed every observation and action.
struct StateLog<'a> {
    obs: Vec<f32>,
    log: HashMap<u64, EpisodeStates>,
    sink: &'a Mutex<HashMap<u64, EpisodeStates>>,
}

impl sim::Policy for StateLog<'_> {
    fn act(&mut self, ep: &mut Episode) -> usize {
        let a = ep.baseline_action();
        ep.observation(&mut self.obs);
        let (rows, actions) = self.log.entry(ep.seed).or_default();
        if ep.steps == 0 {
            rows.clear();
            actions.clear();
        }
        rows.extend_from_slice(&self.obs);
        actions.push(a as u8);
        a
    }
}

impl Drop for StateLog<'_> {
    fn drop(&mut self) {
        self.sink.lock().unwrap().extend(self.log.drain());
    }
}

/// The calibration of `results`, given each episode's logged Q of the actions taken.
fn score(driver: Driver, gamma: f32, results: &[sim::EpisodeSummary], logs: &[Vec<f32>]) -> Calibration {
    let (mut pairs, mut first, mut successes) = (Vec::new(), Vec::new(), 0);
    for (r, qs) in results.iter().zip(logs) {
        debug_assert_eq!(qs.len(), r.steps as usize);
        let reward = r.outcome.reward();
        successes += (r.outcome == Outcome::Success) as usize;
        let t_end = qs.len();
        for (t, &q) in qs.iter().enumerate() {
            pairs.push((q, reward * gamma.powi((t_end - 1 - t) as i32)));
        }
        first.push(qs[0]);
    }
    Calibration::from_pairs(driver, &pairs, &first, successes)
}

/// One stage's calibration under both drivers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CalibRow {
    pub stage: String,
    pub frames: u64,
    pub target_mode: String,
    pub baseline: Calibration,
    pub drl: Calibration,
}

/// Every stage of `run` (stages that fail to load are reported on stderr and skipped).
pub fn calibrate(
    run: &Path,
    episodes: usize,
    seed: u64,
    threads: usize,
    bar: impl Fn(&str) -> ProgressBar,
) -> Result<Vec<CalibRow>> {
    let mut rows = Vec::new();
    for dir in algo::stage::require_stage_dirs(run)? {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let stage = match Stage::load(&dir) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("warning: stage {name} skipped: {e}");
                continue;
            }
        };
        let id = StageId::of(&dir).ok();
        let one = |driver: Driver| {
            let pb = bar(&format!("{name} {}", driver.name()));
            let c = calibrate_stage((&stage, id.as_ref()), driver, episodes, seed, threads, || pb.inc(1));
            pb.finish_and_clear();
            c
        };
        let (baseline, drl) = (one(Driver::Baseline), one(Driver::Drl));
        rows.push(CalibRow {
            stage: name,
            frames: stage.meta.frames,
            target_mode: format!("{:?}", stage.meta.run.train.target_mode).to_lowercase(),
            baseline,
            drl,
        });
    }
    if rows.is_empty() {
        anyhow::bail!("no stage of {} could be loaded", run.display());
    }
    Ok(rows)
}

/// Every (stage, driver) line, baseline first.
fn lines(rows: &[CalibRow]) -> impl Iterator<Item = (&CalibRow, &Calibration)> {
    rows.iter().flat_map(|r| [(r, &r.baseline), (r, &r.drl)])
}

pub fn render(rows: &[CalibRow]) -> String {
    let mut s =
        String::from("stage      frames    target    driver    success  mean Q  mean G    bias   rmse   corr  Q(s0)\n");
    for (r, c) in lines(rows) {
        let (succ, q, g, bias, rmse, corr, q0) = (
            100.0 * c.success_rate,
            c.mean_q,
            c.mean_return,
            c.bias,
            c.rmse,
            c.corr,
            c.mean_q_first,
        );
        s += &format!(
            "{:<10} {:>7}  {:<9} {:<9} {succ:>6.1}%  {q:>6.3}  {g:>6.3}  {bias:>+6.3}  {rmse:>5.3}  {corr:>5.2}  {q0:>5.3}\n",
            r.stage,
            r.frames,
            r.target_mode,
            c.policy.name()
        );
    }
    s
}

pub fn csv(rows: &[CalibRow]) -> String {
    let mut s = String::from(
        "stage,frames,target_mode,driver,success_rate,states,mean_q,mean_return,bias,rmse,corr,mean_q_first\n",
    );
    for (r, c) in lines(rows) {
        s += &format!(
            "{},{},{},{},{:.4},{},{:.5},{:.5},{:.5},{:.5},{:.4},{:.5}\n",
            r.stage,
            r.frames,
            r.target_mode,
            c.policy.name(),
            c.success_rate,
            c.states,
            c.mean_q,
            c.mean_return,
            c.bias,
            c.rmse,
            c.corr,
            c.mean_q_first
        );
    }
    s
}

/// Reliability diagram of the last stage: mean return per Q bin for both drivers, and the diagonal.
pub fn chart(rows: &[CalibRow]) -> crate::plot::Chart {
    use crate::plot::{Chart, Series};
    let last = rows.last().expect("calibrate returns at least one row");
    let line = |c: &Calibration| {
        let pts = c
            .bins
            .iter()
            .filter(|b| b.states > 0)
            .map(|b| (b.mean_q, b.mean_return))
            .collect();
        Series::new(&format!("{} episodes", c.policy.name()), pts)
    };
    Chart {
        title: format!("Q calibration at stage {} ({} target)", last.stage, last.target_mode),
        x_label: "mean Q of the action taken (bin mean)".into(),
        y_label: "discounted return that followed".into(),
        y_range: Some((0.0, 1.0)),
        series: vec![
            line(&last.baseline),
            line(&last.drl),
            Series::new("perfect calibration", vec![(0.0, 0.0), (1.0, 1.0)]).dashed(),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recorded runs are the policies' own runs, episode for episode, and scoring a stage along
    /// the baseline's recorded states gives the Q-values a driven run logs, to the bit.
    #[test]
    fn recorded_runs_are_the_policies_runs_and_their_traces_score_alike() {
        let mut cfg = sim::Config::default();
        cfg.scenario.kind = sim::WorldKind::Cases;
        (cfg.sim.decision_dt, cfg.sim.substeps) = (0.5, 5);
        let sc = sim::Scenario::new(cfg.clone());
        let net_cfg = algo::config::RunConfig {
            hidden: 32,
            ..Default::default()
        }
        .net_config(&cfg);
        let net = Ensemble::new(net_cfg, algo::net::TrainConfig::default(), 2).unwrap();
        let (episodes, threads) = (12, 2);
        let (drl, _) = run_recorded(&sc, &net, Driver::Drl, 3, (episodes, threads), || {});
        let alone = run_lockstep(&sc, 3, episodes, threads, 4, || algo::policy::Drl::new(&net), || {});
        assert_eq!(drl, alone);
        let (base, states) = run_baseline_logged(&sc, 3, (episodes, threads), || {});
        assert_eq!(
            base,
            crate::run_parallel(&sc, 3, episodes, threads, || sim::Baseline, || {})
        );
        let (driven, q) = run_recorded(&sc, &net, Driver::Baseline, 3, (episodes, threads), || {});
        assert_eq!(driven, base);
        let bits =
            |q: &[Vec<f32>]| -> Vec<Vec<u32>> { q.iter().map(|e| e.iter().map(|v| v.to_bits()).collect()).collect() };
        assert_eq!(bits(&q_along(&net, &states, threads)), bits(&q));
        assert!(q.iter().zip(&base).all(|(q, r)| q.len() == r.steps as usize));
    }

    #[test]
    fn perfect_predictions_have_no_bias_and_full_correlation() {
        let pairs: Vec<(f32, f32)> = (0..100).map(|i| (i as f32 / 100.0, i as f32 / 100.0)).collect();
        let c = Calibration::from_pairs(Driver::Baseline, &pairs, &[0.5, 0.7], 1);
        assert!(c.bias.abs() < 1e-9 && c.rmse < 1e-9);
        assert!((c.corr - 1.0).abs() < 1e-6);
        assert_eq!(c.bins.iter().map(|b| b.states).sum::<usize>(), 100);
        assert!(c.bins.iter().all(|b| (b.mean_q - b.mean_return).abs() < 1e-6));
        assert_eq!((c.episodes, c.success_rate), (2, 0.5));
        assert!((c.mean_q_first - 0.6).abs() < 1e-6);
    }

    #[test]
    fn a_saturated_network_shows_its_runaway() {
        // Q near 1 everywhere while returns are 0 or 1: the bias is 1 - mean return, no correlation.
        let pairs: Vec<(f32, f32)> = (0..100).map(|i| (0.98, (i % 3 != 0) as u8 as f32)).collect();
        let c = Calibration::from_pairs(Driver::Drl, &pairs, &[0.98], 1);
        assert!((c.bias - (0.98 - 66.0 / 100.0)).abs() < 1e-6, "{}", c.bias);
        assert_eq!(c.corr, 0.0);
        assert_eq!(c.bins[9].states, 100);
        // Out-of-range Q values land in the end bins.
        let c = Calibration::from_pairs(Driver::Drl, &[(-0.2, 0.0), (1.3, 1.0)], &[0.0], 0);
        assert_eq!((c.bins[0].states, c.bins[9].states), (1, 1));
    }
}
