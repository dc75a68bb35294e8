//! `eval flips`: the paired episodes whose outcome differs between UBRL and the baseline at one stage,
//! and in each every decision the RL branch took, with the counterfactual: from that decision on, a
//! clone of the episode driven by the baseline instead. A decision whose counterfactual succeeds while
//! the next RL decision's (or UBRL's own end) fails is the one that lost the episode.
//!
//! Before its first RL decision a UBRL episode is the baseline's, state for state, so the first
//! counterfactual replays the baseline's own episode (tested: same outcome, same state hash).

use crate::stats::{paired, PairedDiff};
use crate::{par_indexed, run_parallel};
use algo::counts::TrainCounts;
use algo::net::Ensemble;
use algo::policy::decide_at;
use algo::ubrl::UbrlParams;
use anyhow::{bail, Result};
use serde::Serialize;
use sim::{Episode, EpisodeSummary, Outcome, Scenario};

/// A vehicle near the ego at a decision (privileged: what the observation cannot show included).
#[derive(Clone, Debug, Serialize)]
pub struct Near {
    pub distance_m: f64,
    pub speed: f64,
    pub acc: f64,
    pub ignores_ego: bool,
    pub turns: bool,
}

/// One decision the RL branch took, with what decided it and what the baseline would have done.
#[derive(Clone, Debug, Serialize)]
pub struct RlDecision {
    pub step: u32,
    pub time_s: f64,
    pub obs: Vec<f32>,
    pub a_rb: usize,
    pub a_rl: usize,
    pub a_rb_brakes: bool,
    /// End speed (m/s) of a_rl minus that of a_rb (the brake ends at 0).
    pub speed_gain: f64,
    pub n_rl: u32,
    pub n_rb: u32,
    pub p_o: f32,
    pub mean_q_rl: f32,
    pub mean_q_rb: f32,
    pub var_q_rl: f32,
    pub var_q_rb: f32,
    /// The planner's own check predicts a collision for a_rl (what `--planner-guard` refuses).
    pub planner_collides_rl: bool,
    pub ego_speed: f64,
    /// Vehicles within 40 m, nearest first.
    pub near: Vec<Near>,
    /// Outcome of the counterfactual: this decision and everything after it by the baseline.
    pub counterfactual: String,
    pub counterfactual_hash: u64,
    /// This decision changed the outcome: its counterfactual's differs from the next RL decision's
    /// (or from UBRL's own outcome, for the last RL decision).
    pub decisive: bool,
}

/// One paired episode with its RL decisions.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeFlips {
    pub index: usize,
    pub key: u64,
    /// `lost` (baseline succeeded, UBRL did not), `won`, or `same` (RL acted, outcome unchanged).
    pub kind: String,
    pub baseline: String,
    pub ubrl: String,
    pub decisions: Vec<RlDecision>,
}

/// How many of a set of RL decisions have each property.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Traits {
    pub decisions: usize,
    pub planner_collides_rl: usize,
    pub a_rb_brakes: usize,
    pub faster_than_rb: usize,
    pub var_rl_above_0_05: usize,
    pub nearest_ignores_ego: usize,
    pub a_turning_vehicle_near: usize,
    pub n_rl_below_100: usize,
}

impl Traits {
    fn add(&mut self, d: &RlDecision) {
        self.decisions += 1;
        self.planner_collides_rl += d.planner_collides_rl as usize;
        self.a_rb_brakes += d.a_rb_brakes as usize;
        self.faster_than_rb += (d.speed_gain > 0.0) as usize;
        self.var_rl_above_0_05 += (d.var_q_rl > 0.05) as usize;
        self.nearest_ignores_ego += d.near.first().is_some_and(|n| n.ignores_ego) as usize;
        self.a_turning_vehicle_near += d.near.iter().any(|n| n.turns) as usize;
        self.n_rl_below_100 += (d.n_rl < 100) as usize;
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Flips {
    pub stage: String,
    pub world: String,
    pub episodes: usize,
    pub seed: u64,
    pub params: UbrlParams,
    pub baseline_success: f64,
    pub ubrl_success: f64,
    pub ubrl_vs_baseline: PairedDiff,
    pub won: usize,
    pub lost: usize,
    pub decisions: u64,
    pub rl_decisions: usize,
    /// Decisive RL decisions of lost episodes, of won ones, and every RL decision of episodes whose
    /// outcome did not change.
    pub harmful: Traits,
    pub helpful: Traits,
    pub neutral: Traits,
    /// Every episode in which the RL branch acted (flipped ones first).
    pub episodes_with_rl: Vec<EpisodeFlips>,
}

fn outcome_name(o: Outcome) -> String {
    format!("{o:?}").to_lowercase()
}

/// The rest of `ep` driven by the baseline.
fn baseline_from(mut ep: Episode) -> EpisodeSummary {
    loop {
        let a = ep.baseline_action();
        if let Some(o) = ep.step(a).expect("the baseline's actions are valid").outcome {
            return ep.summary(o);
        }
    }
}

fn near(ep: &Episode) -> Vec<Near> {
    let e = &ep.world.ego;
    let mut v: Vec<Near> = ep
        .world
        .npcs
        .iter()
        .map(|n| Near {
            distance_m: (n.x - e.x).hypot(n.y - e.y),
            speed: n.v,
            acc: n.acc,
            ignores_ego: n.driver.ignores_ego,
            turns: ep.world.map.routes[n.route].turn.is_some(),
        })
        .filter(|n| n.distance_m <= 40.0)
        .collect();
    v.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
    v
}

/// One UBRL episode, recording every RL decision and its counterfactual.
pub fn trace(
    sc: &Scenario,
    net: &Ensemble,
    counts: &TrainCounts,
    params: &UbrlParams,
    key: u64,
) -> Result<(EpisodeSummary, Vec<RlDecision>, u64)> {
    let mut ep = sc.episode(key);
    let mut obs = Vec::new();
    let mut out: Vec<RlDecision> = Vec::new();
    let mut decisions = 0;
    loop {
        ep.observation(&mut obs);
        let q = net.q(&obs).map_err(|e| anyhow::anyhow!("ensemble forward: {e}"))?;
        let d = decide_at(ep.plan(), &q, &obs, counts, params);
        decisions += 1;
        if d.used_rl() {
            let plan = ep.plan();
            let (rb, rl) = (&plan.candidates[d.a_rb], &plan.candidates[d.a_rl]);
            let (a_rb_brakes, speed_gain) = (rb.kind == sim::traj::TrajKind::Brake, rl.v_end - rb.v_end);
            let planner_collides_rl = rl.collides;
            // The clone keeps the cached plan, so the baseline from here is the one UBRL overruled.
            let cf = baseline_from(ep.clone());
            out.push(RlDecision {
                step: ep.steps,
                time_s: ep.world.time,
                obs: obs.clone(),
                a_rb: d.a_rb,
                a_rl: d.a_rl,
                a_rb_brakes,
                speed_gain,
                n_rl: d.n_rl,
                n_rb: d.n_rb,
                p_o: d.p_o,
                mean_q_rl: d.mean_q_rl,
                mean_q_rb: d.mean_q_rb,
                var_q_rl: d.var_q_rl,
                var_q_rb: d.var_q_rb,
                planner_collides_rl,
                ego_speed: ep.world.ego.v,
                near: near(&ep),
                counterfactual: outcome_name(cf.outcome),
                counterfactual_hash: cf.hash,
                decisive: false,
            });
        }
        if let Some(o) = ep.step(d.action).map_err(|e| anyhow::anyhow!("{e}"))?.outcome {
            let s = ep.summary(o);
            let next: Vec<String> = out
                .iter()
                .skip(1)
                .map(|d| d.counterfactual.clone())
                .chain(std::iter::once(outcome_name(o)))
                .collect();
            for (d, n) in out.iter_mut().zip(next) {
                d.decisive = d.counterfactual != n;
            }
            return Ok((s, out, decisions));
        }
    }
}

/// `eval flips` at one stage in scenario `sc` (the stage's world or a held-out one).
#[allow(clippy::too_many_arguments)]
pub fn flips(
    sc: &Scenario,
    (net, counts): (&Ensemble, &TrainCounts),
    stage_name: &str,
    world: &str,
    episodes: usize,
    seed: u64,
    threads: usize,
    params: UbrlParams,
    on_done: impl Fn() + Sync,
) -> Result<Flips> {
    let base = run_parallel(sc, seed, episodes, threads, || sim::Baseline, || {});
    let traced = par_indexed(
        episodes,
        threads,
        || (),
        |_, i| trace(sc, net, counts, &params, sc.episode_key(seed, i as u64)),
        on_done,
    );
    let mut ubrl = Vec::with_capacity(episodes);
    let mut with_rl = Vec::new();
    let (mut decisions, mut rl_decisions) = (0u64, 0usize);
    let (mut harmful, mut helpful, mut neutral) = (Traits::default(), Traits::default(), Traits::default());
    for (i, t) in traced.into_iter().enumerate() {
        let (s, ds, n) = t?;
        decisions += n;
        rl_decisions += ds.len();
        let b = &base[i];
        if ds.is_empty() && s != *b {
            bail!("episode {i}: UBRL took no RL decision yet differs from the baseline (non-determinism)");
        }
        let (bs, us) = (b.outcome == Outcome::Success, s.outcome == Outcome::Success);
        let kind = match (bs, us) {
            (true, false) => "lost",
            (false, true) => "won",
            _ => "same",
        };
        for d in &ds {
            match kind {
                "lost" if d.decisive => harmful.add(d),
                "won" if d.decisive => helpful.add(d),
                "same" => neutral.add(d),
                _ => {}
            }
        }
        if !ds.is_empty() {
            with_rl.push(EpisodeFlips {
                index: i,
                key: s.seed,
                kind: kind.into(),
                baseline: outcome_name(b.outcome),
                ubrl: outcome_name(s.outcome),
                decisions: ds,
            });
        }
        ubrl.push(s);
    }
    with_rl.sort_by_key(|e| (e.kind == "same", e.kind != "lost", e.index));
    let succ = |r: &[EpisodeSummary]| r.iter().map(|s| s.outcome == Outcome::Success).collect::<Vec<_>>();
    let (us, bs) = (succ(&ubrl), succ(&base));
    let rate = |v: &[bool]| v.iter().filter(|&&x| x).count() as f64 / v.len().max(1) as f64;
    let won = with_rl.iter().filter(|e| e.kind == "won").count();
    let lost = with_rl.iter().filter(|e| e.kind == "lost").count();
    Ok(Flips {
        stage: stage_name.into(),
        world: world.into(),
        episodes,
        seed,
        params,
        baseline_success: rate(&bs),
        ubrl_success: rate(&us),
        ubrl_vs_baseline: paired(&us, &bs),
        won,
        lost,
        decisions,
        rl_decisions,
        harmful,
        helpful,
        neutral,
        episodes_with_rl: with_rl,
    })
}

impl Flips {
    /// Every flipped episode is listed, and the counts of won and lost add up.
    pub fn decisions_total_consistent(&self) -> bool {
        let listed: usize = self.episodes_with_rl.iter().map(|e| e.decisions.len()).sum();
        let paired = self.ubrl_vs_baseline.only_new == self.won && self.ubrl_vs_baseline.only_reference == self.lost;
        listed == self.rl_decisions && paired
    }

    /// The flipped episodes as a Markdown report: totals, what the decisive decisions share, and one
    /// row per RL decision of every flipped episode.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Flipped episodes: stage {} in world {}\n\n{} episodes (seed {}); baseline {:.1}%, UBRL {:.1}% ({:+.1} pp, one-sided 95% bound {:+.1}, p_worse {:.3}); \
             UBRL won {} and lost {} episodes; the RL branch took {} of {} decisions ({:.2}%).\n\n",
            self.stage,
            self.world,
            self.episodes,
            self.seed,
            100.0 * self.baseline_success,
            100.0 * self.ubrl_success,
            100.0 * self.ubrl_vs_baseline.diff,
            100.0 * self.ubrl_vs_baseline.lo95_one_sided,
            self.ubrl_vs_baseline.p_worse,
            self.won,
            self.lost,
            self.rl_decisions,
            self.decisions,
            100.0 * self.rl_decisions as f64 / self.decisions.max(1) as f64,
        );
        s += "## What the decisive RL decisions share\n\n| decisions | count | planner predicts a collision for a_rl | a_rb brakes | a_rl faster than a_rb | Var Q(s,a_rl) > 0.05 | nearest vehicle ignores the ego | a turning vehicle within 40 m | N_t(s,a_rl) < 100 |\n|---|---|---|---|---|---|---|---|---|\n";
        for (name, t) in [
            ("lost the episode", &self.harmful),
            ("won the episode", &self.helpful),
            ("outcome unchanged (all)", &self.neutral),
        ] {
            s += &format!(
                "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                t.decisions,
                t.planner_collides_rl,
                t.a_rb_brakes,
                t.faster_than_rb,
                t.var_rl_above_0_05,
                t.nearest_ignores_ego,
                t.a_turning_vehicle_near,
                t.n_rl_below_100
            );
        }
        s += "\n## RL decisions of the flipped episodes\n\n| episode | key | kind | baseline | UBRL | step | a_rb | a_rl | N_t(a_rl) | N_t(a_rb) | P_o | mean Q rl / rb | Var Q rl / rb | planner: a_rl collides | counterfactual | decisive |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for e in self.episodes_with_rl.iter().filter(|e| e.kind != "same") {
            for d in &e.decisions {
                s += &format!(
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.3} / {:.3} | {:.4} / {:.4} | {} | {} | {} |\n",
                    e.index,
                    e.key,
                    e.kind,
                    e.baseline,
                    e.ubrl,
                    d.step,
                    d.a_rb,
                    d.a_rl,
                    d.n_rl,
                    d.n_rb,
                    d.p_o,
                    d.mean_q_rl,
                    d.mean_q_rb,
                    d.var_q_rl,
                    d.var_q_rb,
                    if d.planner_collides_rl { "yes" } else { "no" },
                    d.counterfactual,
                    if d.decisive { "yes" } else { "" }
                );
            }
        }
        s
    }

    /// One CSV row per RL decision of every episode in which the RL branch acted.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "episode,key,kind,baseline,ubrl,step,time_s,a_rb,a_rl,a_rb_brakes,speed_gain,n_rl,n_rb,p_o,mean_q_rl,mean_q_rb,var_q_rl,var_q_rb,planner_collides_rl,ego_speed,nearest_m,nearest_ignores_ego,counterfactual,decisive\n",
        );
        for e in &self.episodes_with_rl {
            for d in &e.decisions {
                let n = d.near.first();
                s += &format!(
                    "{},{},{},{},{},{},{:.1},{},{},{},{:.3},{},{},{:.2},{:.5},{:.5},{:.6},{:.6},{},{:.3},{},{},{},{}\n",
                    e.index,
                    e.key,
                    e.kind,
                    e.baseline,
                    e.ubrl,
                    d.step,
                    d.time_s,
                    d.a_rb,
                    d.a_rl,
                    d.a_rb_brakes,
                    d.speed_gain,
                    d.n_rl,
                    d.n_rb,
                    d.p_o,
                    d.mean_q_rl,
                    d.mean_q_rb,
                    d.var_q_rl,
                    d.var_q_rb,
                    d.planner_collides_rl,
                    d.ego_speed,
                    n.map_or(String::new(), |n| format!("{:.2}", n.distance_m)),
                    n.is_some_and(|n| n.ignores_ego),
                    d.counterfactual,
                    d.decisive
                );
            }
        }
        s
    }

    /// Keys of the lost episodes, most RL decisions first (the ones worth drawing).
    pub fn worst(&self, k: usize) -> Vec<u64> {
        let mut lost: Vec<&EpisodeFlips> = self.episodes_with_rl.iter().filter(|e| e.kind == "lost").collect();
        lost.sort_by_key(|e| (std::cmp::Reverse(e.decisions.len()), e.index));
        lost.iter().take(k).map(|e| e.key).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use algo::counts::CountConfig;
    use algo::net::TrainConfig;

    fn setup() -> (Scenario, Ensemble, TrainCounts) {
        let mut cfg = sim::Config::default();
        (cfg.sim.decision_dt, cfg.sim.substeps) = (0.5, 5);
        let sc = Scenario::new(cfg.clone());
        let net_cfg = algo::config::RunConfig {
            hidden: 32,
            ..Default::default()
        }
        .net_config(&cfg);
        // Untrained heads disagree arbitrarily: with the gates open the RL branch acts often.
        let net = Ensemble::new(net_cfg, TrainConfig::default(), 11).unwrap();
        let mut counts = TrainCounts::new(CountConfig::default(), cfg.obs_dim()).unwrap();
        // Three training uses of every action at every state of baseline episode 0.
        let mut ep = sc.episode(sc.episode_key(4, 0));
        let mut o = Vec::new();
        loop {
            ep.observation(&mut o);
            for a in 0..cfg.n_actions() {
                for _ in 0..3 {
                    counts.record(&o, a);
                }
            }
            let a = ep.baseline_action();
            if ep.step(a).unwrap().outcome.is_some() {
                break;
            }
        }
        (sc, net, counts)
    }

    #[test]
    fn counterfactuals_replay_the_baseline_and_forced_rl_decisions_show_their_counts() {
        let (sc, net, counts) = setup();
        let open = UbrlParams {
            p_thres: 0.0,
            n_thres: 0,
            ..Default::default()
        };
        let n = 12;
        let f = flips(&sc, (&net, &counts), "s", "open", n, 4, 2, open, || {}).unwrap();
        let base = run_parallel(&sc, 4, n, 1, || sim::Baseline, || {});
        assert!(f.rl_decisions > 0, "the RL branch was forced to act");
        assert!(f.episodes_with_rl.iter().all(|e| !e.decisions.is_empty()));
        for e in &f.episodes_with_rl {
            // Before its first RL decision the episode is the baseline's: the first counterfactual
            // replays it exactly.
            let first = &e.decisions[0];
            assert_eq!(first.counterfactual_hash, base[e.index].hash, "episode {}", e.index);
            assert_eq!(first.counterfactual, outcome_name(base[e.index].outcome));
            for d in &e.decisions {
                assert_eq!(d.n_rl, counts.count(&d.obs, d.a_rl));
                assert_eq!(d.n_rb, counts.count(&d.obs, d.a_rb));
                assert_ne!(d.a_rl, d.a_rb);
            }
            // Exactly the outcome-changing decisions are decisive; a flipped episode has one.
            if e.kind != "same" {
                assert!(e.decisions.iter().any(|d| d.decisive), "episode {}", e.index);
            }
        }
        assert!(f.decisions_total_consistent());
        assert!(f
            .episodes_with_rl
            .iter()
            .any(|e| e.decisions.iter().any(|d| d.n_rl == 3 || d.n_rb == 3)));
        // With p_thres = 1 nothing is taken and nothing flips.
        let shut = UbrlParams { p_thres: 1.0, ..open };
        let g = flips(&sc, (&net, &counts), "s", "open", n, 4, 2, shut, || {}).unwrap();
        assert_eq!((g.rl_decisions, g.won, g.lost), (0, 0, 0));
        assert_eq!(g.ubrl_success, g.baseline_success);
    }

    #[test]
    fn the_planner_guard_takes_no_action_the_planner_predicts_to_collide() {
        let (sc, net, counts) = setup();
        let guarded = UbrlParams {
            p_thres: 0.0,
            n_thres: 0,
            ..Default::default()
        }
        .guarded();
        let f = flips(&sc, (&net, &counts), "s", "open", 12, 4, 2, guarded, || {}).unwrap();
        assert!(f.rl_decisions > 0);
        let all = f.episodes_with_rl.iter().flat_map(|e| &e.decisions);
        assert!(all.clone().all(|d| !d.planner_collides_rl));
    }
}
