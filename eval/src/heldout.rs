//! `eval heldout`: every stage of a run in a list of worlds (held-out ones and, for the library gain,
//! the trained one), with UBRL under several remedies at once. Per world the baseline runs once and
//! per stage DRL runs once; every UBRL variant faces the same episodes, so each comparison is paired.
//! An optional reference run (a plain DQN: one head) is scored on the same episodes with its greedy
//! policy at its last stage, for the goal "within 1 pp of the better of the baseline and a plain
//! DQN in every world".

use crate::stages::run_ubrl;
use crate::stats::{paired, PairedDiff};
use crate::{run_lockstep, run_parallel, Report, World, LOCKSTEP_SLOTS};
use algo::policy::Drl;
use algo::stage::Stage;
use algo::ubrl::UbrlParams;
use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A named UBRL setting: `none` (the paper's rule), `guard` (the planner guard), `var:V` (a
/// variance ceiling), or several joined by `+` (`guard+var:0.05`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Remedy {
    pub name: String,
    pub params: UbrlParams,
}

/// Parse a comma-separated list of remedies over the base thresholds.
pub fn parse_remedies(s: &str, base: UbrlParams) -> Result<Vec<Remedy>> {
    let mut out: Vec<Remedy> = Vec::new();
    for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        let mut p = base;
        for part in name.split('+') {
            match part {
                "none" => {}
                "guard" => p.planner_guard = true,
                _ => match part.strip_prefix("var:").map(str::parse::<f32>) {
                    Some(Ok(v)) => p.var_thres = Some(v),
                    _ => bail!("unknown remedy {part:?}: expected none, guard or var:V (joined with +)"),
                },
            }
        }
        p.validate().with_context(|| format!("remedy {name}"))?;
        if out.iter().any(|r| r.name == name) {
            bail!("remedy {name} is listed twice");
        }
        out.push(Remedy {
            name: name.into(),
            params: p,
        });
    }
    if out.is_empty() {
        bail!("no remedy given");
    }
    Ok(out)
}

/// One UBRL variant at one stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Variant {
    pub remedy: String,
    pub report: Report,
    pub vs_baseline: PairedDiff,
    pub rl_share: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeldoutStage {
    pub stage: String,
    pub frames: u64,
    pub drl: Report,
    pub drl_vs_baseline: PairedDiff,
    pub ubrl: Vec<Variant>,
}

/// The reference policy (a plain DQN's greedy action) in one world.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Reference {
    pub run: String,
    pub stage: String,
    pub report: Report,
    pub vs_baseline: PairedDiff,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeldoutWorld {
    pub world: String,
    pub suffix: String,
    pub episodes: usize,
    pub seed: u64,
    pub baseline: Report,
    pub reference: Option<Reference>,
    pub stages: Vec<HeldoutStage>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Heldout {
    pub remedies: Vec<Remedy>,
    pub worlds: Vec<HeldoutWorld>,
}

/// What `eval heldout` needs besides the run.
pub struct Plan<'a> {
    pub worlds: &'a [World],
    pub remedies: &'a [Remedy],
    /// Episodes per world (capped at a library's size); `None`: every case, or 1000 in open traffic.
    pub episodes: Option<usize>,
    pub seed: u64,
    pub threads: usize,
    pub reference: Option<&'a Path>,
}

fn load_stages(run: &Path) -> Result<Vec<(String, Stage)>> {
    let mut v = Vec::new();
    for dir in algo::stage::require_stage_dirs(run)? {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let st = Stage::load(&dir).map_err(|e| anyhow::anyhow!("stage {name}: {e}"))?;
        v.push((name, st));
    }
    Ok(v)
}

/// The reference run's last stage, refused if it does not see the world the way the run does.
fn load_reference(path: &Path, run_cfg: &sim::Config) -> Result<(String, Stage)> {
    let (name, st) = load_stages(path)?.pop().context("reference run has no stage")?;
    let c = &st.meta.scenario;
    if c.obs != run_cfg.obs || c.sim != run_cfg.sim || c.planner != run_cfg.planner {
        bail!(
            "reference run {} was trained with another observation, timing or planner than the run",
            path.display()
        );
    }
    Ok((name, st))
}

/// Evaluate `plan` over every stage of `run`; `bar` makes a progress bar, `note` gets one line per
/// finished world and stage (for logs, where bars are not drawn).
pub fn evaluate(
    run: &Path,
    plan: &Plan,
    bar: impl Fn(&str, usize) -> ProgressBar,
    note: impl Fn(String),
) -> Result<Heldout> {
    let stages = load_stages(run)?;
    let cfg0 = stages[0].1.meta.scenario.clone();
    let reference = plan.reference.map(|p| load_reference(p, &cfg0)).transpose()?;
    let mut worlds = Vec::new();
    for w in plan.worlds {
        let sc = sim::Scenario::new(w.apply(&cfg0)?);
        let n = match (plan.episodes, sc.n_cases()) {
            (Some(e), 0) => e,
            (Some(e), c) => e.min(c),
            (None, _) => crate::episodes_for(&sc, None)?,
        };
        let label = w.label();
        let pb = bar(&format!("{label} baseline"), n);
        let t = std::time::Instant::now();
        let r = run_parallel(&sc, plan.seed, n, plan.threads, || sim::Baseline, || pb.inc(1));
        pb.finish_and_clear();
        let baseline = Report::new("baseline", plan.seed, &r, t.elapsed().as_secs_f64());
        let base_succ = baseline.successes();
        let score = |net: &algo::net::Ensemble, what: &str| {
            let pb = bar(what, n);
            let t = std::time::Instant::now();
            let r = run_lockstep(
                &sc,
                plan.seed,
                n,
                plan.threads,
                LOCKSTEP_SLOTS,
                || Drl::new(net),
                || pb.inc(1),
            );
            pb.finish_and_clear();
            Report::new("drl", plan.seed, &r, t.elapsed().as_secs_f64())
        };
        let reference = reference.as_ref().map(|(name, st)| {
            let report = score(&st.net, &format!("{label} reference"));
            Reference {
                run: plan.reference.unwrap().display().to_string(),
                stage: name.clone(),
                vs_baseline: paired(&report.successes(), &base_succ),
                report,
            }
        });
        let mut rows = Vec::new();
        for (name, st) in &stages {
            let drl = score(&st.net, &format!("{label} {name} drl"));
            let mut ubrl = Vec::new();
            for rem in plan.remedies {
                let pb = bar(&format!("{label} {name} ubrl {}", rem.name), n);
                let t = std::time::Instant::now();
                let (r, stats) = run_ubrl(&sc, st, rem.params, plan.seed, n, plan.threads, &pb);
                let report = Report::new("ubrl", plan.seed, &r, t.elapsed().as_secs_f64());
                ubrl.push(Variant {
                    remedy: rem.name.clone(),
                    vs_baseline: paired(&report.successes(), &base_succ),
                    rl_share: stats.rl_share(),
                    report,
                });
            }
            note(format!(
                "heldout: {label} stage {name}: baseline {:.1}%, DRL {:.1}%, UBRL {}",
                100.0 * baseline.success.rate,
                100.0 * drl.success.rate,
                ubrl.iter()
                    .map(|u| format!("{} {:.1}%", u.remedy, 100.0 * u.report.success.rate))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
            rows.push(HeldoutStage {
                stage: name.clone(),
                frames: st.meta.frames,
                drl_vs_baseline: paired(&drl.successes(), &base_succ),
                drl,
                ubrl,
            });
        }
        worlds.push(HeldoutWorld {
            world: label,
            suffix: w.suffix(),
            episodes: n,
            seed: plan.seed,
            baseline,
            reference,
            stages: rows,
        });
    }
    Ok(Heldout {
        remedies: plan.remedies.to_vec(),
        worlds,
    })
}

/// One remedy in one world over every stage.
#[derive(Clone, Debug, Serialize)]
pub struct Verdict {
    pub world: String,
    pub remedy: String,
    /// The least favourable one-sided 95% lower bound of UBRL − baseline over the stages, and where.
    pub worst_lo95: f64,
    pub worst_stage: String,
    /// Stages whose one-sided 95% lower bound is below −1 pp (the goal allows none).
    pub stages_below_minus_1pp: usize,
    pub final_diff: f64,
    /// Last stage's UBRL minus max(baseline, reference) (when a reference was scored).
    pub final_vs_best: Option<f64>,
}

impl Heldout {
    pub fn verdicts(&self) -> Vec<Verdict> {
        let mut v = Vec::new();
        for w in &self.worlds {
            for (k, rem) in self.remedies.iter().enumerate() {
                let diffs: Vec<(&str, &PairedDiff)> = w
                    .stages
                    .iter()
                    .map(|s| (s.stage.as_str(), &s.ubrl[k].vs_baseline))
                    .collect();
                let Some(&(worst_stage, worst)) = diffs
                    .iter()
                    .min_by(|a, b| a.1.lo95_one_sided.total_cmp(&b.1.lo95_one_sided))
                else {
                    continue;
                };
                let last = &w.stages.last().unwrap().ubrl[k];
                let best = w
                    .reference
                    .as_ref()
                    .map(|r| r.report.success.rate.max(w.baseline.success.rate));
                v.push(Verdict {
                    world: w.world.clone(),
                    remedy: rem.name.clone(),
                    worst_lo95: worst.lo95_one_sided,
                    worst_stage: worst_stage.into(),
                    stages_below_minus_1pp: diffs.iter().filter(|d| d.1.lo95_one_sided < -0.01).count(),
                    final_diff: last.vs_baseline.diff,
                    final_vs_best: best.map(|b| last.report.success.rate - b),
                });
            }
        }
        v
    }

    /// The summary and per-stage tables as Markdown (REPORT.md's "Held-out worlds" section reads
    /// the same JSON).
    pub fn markdown(&self) -> String {
        let pp = |x: f64| format!("{:+.1}", 100.0 * x);
        let mut s = String::from(
            "| world | episodes | baseline | plain DQN (reference) | remedy | final UBRL | final UBRL − baseline | worst one-sided 95% bound (stage) | stages with bound < −1 pp | final UBRL − best of baseline and DQN |\n|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for v in self.verdicts() {
            let w = self.worlds.iter().find(|w| w.world == v.world).unwrap();
            let k = self.remedies.iter().position(|r| r.name == v.remedy).unwrap();
            s += &format!(
                "| {} | {} | {:.1}% | {} | {} | {:.1}% | {} | {} ({}) | {} | {} |\n",
                v.world,
                w.episodes,
                100.0 * w.baseline.success.rate,
                w.reference
                    .as_ref()
                    .map_or("—".into(), |r| format!("{:.1}%", 100.0 * r.report.success.rate)),
                v.remedy,
                100.0 * w.stages.last().unwrap().ubrl[k].report.success.rate,
                pp(v.final_diff),
                pp(v.worst_lo95),
                v.worst_stage,
                v.stages_below_minus_1pp,
                v.final_vs_best.map_or("—".into(), pp)
            );
        }
        s += "\n### Every stage: UBRL − baseline in pp (one-sided 95% lower bound) per remedy; DRL − baseline\n\n| world | stage |";
        for r in &self.remedies {
            s += &format!(" {} |", r.name);
        }
        s += " DRL |\n|---|---|";
        s += &"---|".repeat(self.remedies.len() + 1);
        s += "\n";
        for w in &self.worlds {
            for st in &w.stages {
                s += &format!("| {} | {} |", w.world, st.stage);
                for u in &st.ubrl {
                    s += &format!(" {} ({}) |", pp(u.vs_baseline.diff), pp(u.vs_baseline.lo95_one_sided));
                }
                s += &format!(" {} |\n", pp(st.drl_vs_baseline.diff));
            }
        }
        s
    }

    /// One CSV row per world, stage and remedy.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "world,stage,frames,remedy,baseline_success,ubrl_success,ubrl_minus_baseline,ubrl_minus_baseline_lo95,p_ubrl_worse,rl_share,drl_success\n",
        );
        for w in &self.worlds {
            for st in &w.stages {
                for u in &st.ubrl {
                    s += &format!(
                        "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{:.4}\n",
                        w.world,
                        st.stage,
                        st.frames,
                        u.remedy,
                        w.baseline.success.rate,
                        u.report.success.rate,
                        u.vs_baseline.diff,
                        u.vs_baseline.lo95_one_sided,
                        u.vs_baseline.p_worse,
                        u.rl_share,
                        st.drl.success.rate
                    );
                }
            }
        }
        s
    }
}
