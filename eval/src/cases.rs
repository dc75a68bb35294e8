//! `eval cases`: terminal state–action pairs with high, low and zero training counts, and how the ten
//! heads' Q-values, their variance and N_t evolve across stages (the paper's uncertainty figures).
//!
//! A pair is *terminal* when taking the action ends the episode, so its true value is the terminal
//! reward, known exactly: episodes are pure functions of seed and actions, so every action at the
//! last state of a baseline episode can be tried on a clone of that episode.

use crate::plot::{Chart, Series};
use algo::qtable::mean_var;
use algo::stage::Stage;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One terminal pair: where it comes from and its true value.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Pair {
    pub seed: u64,
    /// Decision index of the state in its episode.
    pub step: u32,
    pub action: usize,
    /// The baseline's action at that state.
    pub baseline_action: usize,
    pub outcome: String,
    pub true_value: f32,
    pub obs: Vec<f32>,
}

/// One pair's numbers at one stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AtStage {
    pub stage: String,
    pub frames: u64,
    pub q: Vec<f32>,
    pub mean: f32,
    pub variance: f32,
    pub count: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Case {
    /// `high`, `low` or `zero` (training count at the last stage).
    pub name: String,
    pub pair: Pair,
    pub stages: Vec<AtStage>,
}

/// All terminal pairs of one count group at the last stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Group {
    pub name: String,
    pub pairs: usize,
    pub mean_variance: f64,
    pub mean_abs_error: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Cases {
    pub episodes: usize,
    pub base_seed: u64,
    pub n_thres: u32,
    pub last_stage: String,
    pub cases: Vec<Case>,
    /// Every terminal pair found, grouped by its count at the last stage: zero, low (0 < N_t <
    /// n_thres), high (N_t >= n_thres).
    pub groups: Vec<Group>,
}

/// Terminal pairs from the last state of `episodes` baseline episodes: the baseline's own final action
/// and every other action that also ends the episode in one step.
pub fn terminal_pairs(sc: &sim::Scenario, base_seed: u64, episodes: usize) -> Vec<Pair> {
    let mut out = Vec::new();
    for i in 0..episodes as u64 {
        let seed = sc.episode_key(base_seed, i);
        let mut ep = sc.episode(seed);
        loop {
            let a_rb = ep.baseline_action();
            let mut obs = Vec::new();
            ep.observation(&mut obs);
            let before = ep.clone();
            let info = ep.step(a_rb).expect("baseline actions are valid");
            if info.outcome.is_none() {
                continue;
            }
            for a in 0..before.n_actions() {
                let mut e = before.clone();
                if let Some(o) = e.step(a).expect("actions below n_actions are valid").outcome {
                    out.push(Pair {
                        seed,
                        step: before.steps,
                        action: a,
                        baseline_action: a_rb,
                        outcome: format!("{o:?}").to_lowercase(),
                        true_value: o.reward(),
                        obs: obs.clone(),
                    });
                }
            }
            break;
        }
    }
    out
}

fn at_stage(stage: &Stage, name: &str, p: &Pair) -> Result<AtStage> {
    let q = stage.net.q(&p.obs).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (mean, variance) = mean_var(&q, p.action);
    Ok(AtStage {
        stage: name.to_string(),
        frames: stage.meta.frames,
        q: q.iter().map(|h| h[p.action]).collect(),
        mean,
        variance,
        count: stage.counts.count(&p.obs, p.action),
    })
}

/// Find the pairs on the last loadable stage, pick the three cases, and follow them over every stage.
pub fn cases(run: &Path, episodes: usize, base_seed: u64, n_thres: u32) -> Result<Cases> {
    let dirs = algo::stage::require_stage_dirs(run)?;
    let mut stages = Vec::new();
    for d in &dirs {
        let name = d.file_name().unwrap().to_string_lossy().to_string();
        match Stage::load(d) {
            Ok(s) => stages.push((name, s)),
            Err(e) => eprintln!("warning: stage {name} skipped: {e}"),
        }
    }
    let Some((last_name, last)) = stages.last() else {
        bail!("no loadable stage under {}", run.join("stages").display());
    };
    let sc = sim::Scenario::new(last.meta.scenario.clone());
    let pairs = terminal_pairs(&sc, base_seed, episodes);
    if pairs.is_empty() {
        bail!("no terminal pairs found in {episodes} episodes");
    }
    let last_at: Vec<AtStage> = pairs
        .iter()
        .map(|p| at_stage(last, last_name, p))
        .collect::<Result<_>>()?;
    // Cases: the most-trained pair, the least-trained pair that was trained at all, and the first
    // never-trained pair (in seed order, so the choice is reproducible and not tuned).
    // (A pair never trained is not "high", even when no pair was trained: an empty table.)
    let high = (0..pairs.len())
        .filter(|&i| last_at[i].count > 0)
        .max_by_key(|&i| (last_at[i].count, std::cmp::Reverse(i)));
    let low = (0..pairs.len())
        .filter(|&i| last_at[i].count > 0)
        .min_by_key(|&i| (last_at[i].count, i));
    let zero = (0..pairs.len()).find(|&i| last_at[i].count == 0);
    let mut out = Vec::new();
    for (name, idx) in [("high", high), ("low", low), ("zero", zero)] {
        let Some(i) = idx else {
            eprintln!(
                "warning: no terminal pair with a {name} count among {} pairs",
                pairs.len()
            );
            continue;
        };
        let series = stages
            .iter()
            .map(|(n, s)| at_stage(s, n, &pairs[i]))
            .collect::<Result<Vec<_>>>()?;
        out.push(Case {
            name: name.to_string(),
            pair: pairs[i].clone(),
            stages: series,
        });
    }
    let group = |name: &str, f: &dyn Fn(u32) -> bool| {
        let idx: Vec<usize> = (0..pairs.len()).filter(|&i| f(last_at[i].count)).collect();
        let n = idx.len().max(1) as f64;
        Group {
            name: name.to_string(),
            pairs: idx.len(),
            // `+ 0.0`: an empty group's float sum is −0.0, which would print as "-0.00000".
            mean_variance: idx.iter().map(|&i| last_at[i].variance as f64).sum::<f64>() / n + 0.0,
            mean_abs_error: idx
                .iter()
                .map(|&i| (last_at[i].mean - pairs[i].true_value).abs() as f64)
                .sum::<f64>()
                / n
                + 0.0,
        }
    };
    let groups = vec![
        group("zero", &|c| c == 0),
        group("low", &|c| c > 0 && c < n_thres),
        group("high", &|c| c >= n_thres),
    ];
    Ok(Cases {
        episodes,
        base_seed,
        n_thres,
        last_stage: last_name.clone(),
        cases: out,
        groups,
    })
}

impl Cases {
    pub fn render(&self) -> String {
        let mut s = format!(
            "terminal pairs from {} baseline episodes, counts at stage {}\n",
            self.episodes, self.last_stage
        );
        for c in &self.cases {
            let last = c.stages.last().unwrap();
            s += &format!(
                "  {:<4} seed {} decision {} action {} ({}; true value {}): N_t {} , mean Q {:.3}, variance {:.5}\n",
                c.name,
                c.pair.seed,
                c.pair.step,
                c.pair.action,
                c.pair.outcome,
                c.pair.true_value,
                last.count,
                last.mean,
                last.variance
            );
        }
        s += "  all terminal pairs by count group at the last stage:\n";
        for g in &self.groups {
            s += &format!(
                "    {:<4} {:>5} pairs  mean variance {:.5}  mean |mean Q - true| {:.3}\n",
                g.name, g.pairs, g.mean_variance, g.mean_abs_error
            );
        }
        s
    }

    pub fn csv(&self) -> String {
        let mut s = String::from("case,stage,frames,count,mean_q,variance,true_value");
        for h in 0..self.cases.first().map_or(0, |c| c.stages[0].q.len()) {
            s += &format!(",q_head{h}");
        }
        s.push('\n');
        for c in &self.cases {
            for a in &c.stages {
                s += &format!(
                    "{},{},{},{},{:.5},{:.6},{}",
                    c.name, a.stage, a.frames, a.count, a.mean, a.variance, c.pair.true_value
                );
                for q in &a.q {
                    s += &format!(",{q:.5}");
                }
                s.push('\n');
            }
        }
        s
    }

    /// Per case: the heads' Q-values across stages against the true value.
    pub fn q_chart(c: &Case) -> Chart {
        let mut series: Vec<Series> = (0..c.stages[0].q.len())
            .map(|h| {
                Series::new(
                    &format!("head {h}"),
                    c.stages.iter().map(|a| (a.frames as f64, a.q[h] as f64)).collect(),
                )
            })
            .collect();
        let (x0, x1) = (c.stages[0].frames as f64, c.stages.last().unwrap().frames as f64);
        series.push(
            Series::new(
                "true value",
                vec![(x0, c.pair.true_value as f64), (x1, c.pair.true_value as f64)],
            )
            .dashed(),
        );
        Chart {
            title: format!(
                "Q of the ten heads, {}-count pair (seed {}, action {}, {})",
                c.name, c.pair.seed, c.pair.action, c.pair.outcome
            ),
            x_label: "collected frames".into(),
            y_label: "Q(s, a)".into(),
            y_range: None,
            series,
        }
    }

    /// Variance and N_t of the three cases across stages.
    pub fn uncertainty_charts(&self) -> (Chart, Chart) {
        let per_case = |what: &str, y: fn(&AtStage) -> f64| -> Vec<Series> {
            self.cases
                .iter()
                .map(|c| {
                    Series::new(
                        &format!("{} {what}", c.name),
                        c.stages.iter().map(|a| (a.frames as f64, y(a))).collect(),
                    )
                })
                .collect()
        };
        let var = per_case("variance", |a| a.variance as f64);
        let cnt = per_case("count", |a| a.count as f64);
        (
            Chart {
                title: "Ensemble variance of Q(s, a) across stages".into(),
                x_label: "collected frames".into(),
                y_label: "variance over heads".into(),
                y_range: None,
                series: var,
            },
            Chart {
                title: "Training count N_t(s, a) across stages".into(),
                x_label: "collected frames".into(),
                y_label: "N_t(s, a)".into(),
                y_range: None,
                series: cnt,
            },
        )
    }
}
