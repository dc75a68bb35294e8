//! `eval report`: `REPORT.md` in the run folder from the JSON the other subcommands wrote, with the
//! paper's six claims each checked by a rule fixed in advance (below), never tuned to the data.
//!
//! Rules (5% one-sided exact McNemar tests on the shared seeds unless said otherwise):
//! 1. UBRL ≥ baseline at every stage: no stage where UBRL is significantly worse than the baseline.
//! 2. UBRL improves with training: UBRL at the last stage significantly better than at the first.
//! 3. DRL below the baseline early, above it later: significantly worse at the first stage and
//!    significantly better at the last.
//! 4. Larger p_thres ⇒ less DRL activation, p_thres = 1 ≡ baseline: at every swept stage the
//!    activation never rises as p_thres rises, and every p_thres = 1 row reproduces the baseline's
//!    episodes exactly (same simulator state hashes).
//! 5. n_thres = 0 worse than a moderate value, too large hurts: at some swept stage the best value
//!    strictly between the smallest and largest swept n_thres is significantly better than n_thres = 0
//!    and better (point estimate) than the largest value.
//! 6. Zero-count pairs have the highest ensemble variance: over all terminal pairs at the last stage,
//!    the zero-count group's mean variance exceeds the low- and high-count groups'.

use crate::cases::Cases;
use crate::stages::StageRow;
use crate::stats::paired;
use crate::sweep::Sweep;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::Path;

#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Holds,
    DoesNotHold,
    NotChecked,
}

impl Verdict {
    fn word(&self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::DoesNotHold => "does not hold",
            Verdict::NotChecked => "not checked",
        }
    }

    fn of(b: bool) -> Verdict {
        if b {
            Verdict::Holds
        } else {
            Verdict::DoesNotHold
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Claim {
    pub number: u8,
    pub claim: &'static str,
    pub verdict: Verdict,
    pub evidence: String,
}

const ALPHA: f64 = 0.05;

fn read<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let v = serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    Ok(Some(v))
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// A claim's verdict and the evidence for it.
type Finding = (Verdict, String);

fn missing(what: &str) -> Finding {
    (Verdict::NotChecked, format!("no {what} in the run folder"))
}

/// Evaluate the six claims from whatever outputs exist.
pub fn claims(stages: Option<&[StageRow]>, p: Option<&Sweep>, n: Option<&Sweep>, cases: Option<&Cases>) -> Vec<Claim> {
    let ok: Vec<&StageRow> = stages
        .unwrap_or_default()
        .iter()
        .filter(|r| r.error.is_none() && r.ubrl.is_some())
        .collect();
    let found = [
        (
            1,
            "UBRL is never worse than the baseline, at every stage",
            never_worse(&ok),
        ),
        (2, "UBRL improves with training", ubrl_improves(&ok)),
        (
            3,
            "DRL is below the baseline early in training and above it later",
            drl_crosses(&ok),
        ),
        (
            4,
            "larger p_thres gives less DRL activation; p_thres = 1 is the baseline",
            p_thres_monotone(p),
        ),
        (
            5,
            "n_thres = 0 is worse than a moderate n_thres, and too large a value hurts",
            n_thres_moderate(n),
        ),
        (
            6,
            "zero-count state–action pairs have the highest ensemble variance",
            zero_count_variance(cases),
        ),
    ];
    found
        .into_iter()
        .map(|(number, claim, (verdict, evidence))| Claim {
            number,
            claim,
            verdict,
            evidence,
        })
        .collect()
}

/// Claim 1: UBRL is never worse than the baseline, at every stage.
fn never_worse(ok: &[&StageRow]) -> Finding {
    if ok.is_empty() {
        missing("stages.json (run `eval stages`)")
    } else {
        let worst = ok
            .iter()
            .min_by(|a, b| {
                let (x, y) = (a.ubrl_vs_baseline.unwrap(), b.ubrl_vs_baseline.unwrap());
                x.p_worse.total_cmp(&y.p_worse)
            })
            .unwrap();
        let d = worst.ubrl_vs_baseline.unwrap();
        let bad: Vec<String> = ok
            .iter()
            .filter(|r| r.ubrl_vs_baseline.unwrap().p_worse < ALPHA)
            .map(|r| r.frames.to_string())
            .collect();
        (
        Verdict::of(bad.is_empty()),
        format!(
            "{} of {} stages significantly worse than the baseline{}; least favourable stage {} frames: UBRL − baseline = {:+.1} pp (one-sided 95% lower bound {:+.1} pp, McNemar p_worse = {:.3})",
            bad.len(),
            ok.len(),
            if bad.is_empty() { String::new() } else { format!(" (at {} frames)", bad.join(", ")) },
            worst.frames,
            100.0 * d.diff,
            100.0 * d.lo95_one_sided,
            d.p_worse
        ),
    )
    }
}

/// Claim 2: UBRL improves with training.
fn ubrl_improves(ok: &[&StageRow]) -> Finding {
    if ok.len() < 2 {
        missing("two evaluated stages")
    } else {
        let (f, l) = (ok[0].ubrl.as_ref().unwrap(), ok.last().unwrap().ubrl.as_ref().unwrap());
        let d = paired(&l.successes(), &f.successes());
        (
            Verdict::of(d.p_better < ALPHA),
            format!(
                "UBRL {} at {} frames → {} at {} frames ({:+.1} pp, McNemar p_better = {:.3})",
                pct(f.success.rate),
                ok[0].frames,
                pct(l.success.rate),
                ok.last().unwrap().frames,
                100.0 * d.diff,
                d.p_better
            ),
        )
    }
}

/// Claim 3: DRL is below the baseline early in training and above it later.
fn drl_crosses(ok: &[&StageRow]) -> Finding {
    if ok.len() < 2 {
        missing("two evaluated stages")
    } else {
        let (f, l) = (ok[0], *ok.last().unwrap());
        let (df, dl) = (f.drl_vs_baseline.unwrap(), l.drl_vs_baseline.unwrap());
        (
            Verdict::of(df.p_worse < ALPHA && dl.p_better < ALPHA),
            format!(
                "DRL − baseline {:+.1} pp at {} frames (p_worse = {:.3}), {:+.1} pp at {} frames (p_better = {:.3})",
                100.0 * df.diff,
                f.frames,
                df.p_worse,
                100.0 * dl.diff,
                l.frames,
                dl.p_better
            ),
        )
    }
}

/// Claim 4: larger p_thres gives less DRL activation; p_thres = 1 is the baseline.
fn p_thres_monotone(p: Option<&Sweep>) -> Finding {
    match p {
        None => missing("sweep_p_thres.json (run `eval sweep --param p_thres`)"),
        Some(s) => {
            let mut mono = true;
            let mut stages: Vec<&str> = s.rows.iter().map(|r| r.stage.as_str()).collect();
            stages.dedup();
            for st in &stages {
                let mut rows: Vec<_> = s.rows.iter().filter(|r| r.stage == *st).collect();
                rows.sort_by(|a, b| a.value.total_cmp(&b.value));
                mono &= rows.windows(2).all(|w| w[1].rl_share <= w[0].rl_share + 1e-12);
            }
            let ones: Vec<_> = s.rows.iter().filter(|r| r.value == 1.0).collect();
            let same = !ones.is_empty() && ones.iter().all(|r| r.identical_to_baseline);
            (
                Verdict::of(mono && same),
                format!(
                    "activation {} as p_thres rises over {} stage(s); p_thres = 1 {}",
                    if mono { "never rises" } else { "rises somewhere" },
                    stages.len(),
                    if ones.is_empty() {
                        "was not swept".to_string()
                    } else if same {
                        "reproduces the baseline episode for episode".to_string()
                    } else {
                        "differs from the baseline".to_string()
                    }
                ),
            )
        }
    }
}

/// Claim 5: n_thres = 0 is worse than a moderate n_thres, and too large a value hurts.
fn n_thres_moderate(n: Option<&Sweep>) -> Finding {
    match n {
        None => missing("sweep_n_thres.json (run `eval sweep --param n_thres`)"),
        Some(s) => {
            let mut stages: Vec<&str> = s.rows.iter().map(|r| r.stage.as_str()).collect();
            stages.dedup();
            let mut holds = false;
            let mut notes = Vec::new();
            for st in &stages {
                let mut rows: Vec<_> = s.rows.iter().filter(|r| r.stage == *st).collect();
                rows.sort_by(|a, b| a.value.total_cmp(&b.value));
                let (Some(zero), Some(max)) = (rows.iter().find(|r| r.value == 0.0), rows.last()) else {
                    notes.push(format!("stage {st}: n_thres = 0 not swept"));
                    continue;
                };
                let Some(best) = rows[1..rows.len() - 1]
                    .iter()
                    .max_by(|a, b| a.ubrl.success.rate.total_cmp(&b.ubrl.success.rate))
                else {
                    notes.push(format!("stage {st}: no moderate value swept"));
                    continue;
                };
                let d = paired(&best.ubrl.successes(), &zero.ubrl.successes());
                let ok = d.p_better < ALPHA && best.ubrl.success.rate > max.ubrl.success.rate;
                holds |= ok;
                notes.push(format!(
                    "stage {st}: n_thres 0 → {}, best moderate {} → {} (p_better vs 0 = {:.3}), largest {} → {}",
                    pct(zero.ubrl.success.rate),
                    best.value,
                    pct(best.ubrl.success.rate),
                    d.p_better,
                    max.value,
                    pct(max.ubrl.success.rate)
                ));
            }
            (Verdict::of(holds), notes.join("; "))
        }
    }
}

/// Claim 6: zero-count state–action pairs have the highest ensemble variance.
fn zero_count_variance(cases: Option<&Cases>) -> Finding {
    match cases {
        None => missing("cases.json (run `eval cases`)"),
        Some(c) => {
            let g = |name: &str| c.groups.iter().find(|g| g.name == name && g.pairs > 0);
            match g("zero") {
                None => (Verdict::NotChecked, "no zero-count terminal pair was found".to_string()),
                Some(z) => {
                    let others: Vec<_> = ["low", "high"].iter().filter_map(|n| g(n)).collect();
                    let holds = others.iter().all(|o| z.mean_variance > o.mean_variance);
                    (
                        Verdict::of(holds && !others.is_empty()),
                        c.groups
                            .iter()
                            .map(|g| format!("{}: {} pairs, mean variance {:.5}", g.name, g.pairs, g.mean_variance))
                            .collect::<Vec<_>>()
                            .join("; "),
                    )
                }
            }
        }
    }
}

/// Write `REPORT.md` (and `claims.json`) into `run`; returns the report's path.
/// The last evaluated stage's success per case group (empty outside the case world).
fn groups_section(rows: &[StageRow]) -> String {
    let Some(l) = rows.iter().rev().find(|r| r.error.is_none()) else {
        return String::new();
    };
    let (Some(d), Some(u)) = (&l.drl, &l.ubrl) else {
        return String::new();
    };
    if l.baseline.groups.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "\n## Per case group (stage {}, {} frames)\n\n| vehicles | cases | baseline | DRL | UBRL |\n|---|---|---|---|---|\n",
        l.stage, l.frames
    );
    for ((b, dr), ub) in l.baseline.groups.iter().zip(&d.groups).zip(&u.groups) {
        s += &format!(
            "| {} | {} | {} | {} | {} |\n",
            b.vehicles,
            b.episodes,
            pct(b.success_rate()),
            pct(dr.success_rate()),
            pct(ub.success_rate())
        );
    }
    s
}

/// The held-out evaluations (`eval stages --world ...`, files `stages_<world>.json`) at their last
/// stage, with the same paired statistics.
fn held_out_section(run: &Path) -> Result<String> {
    let mut files: Vec<_> = std::fs::read_dir(run)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap_or_default().to_string_lossy();
            n.starts_with("stages_") && n.ends_with(".json")
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Ok(String::new());
    }
    let mut s = "\n## Held-out worlds (never trained on)\n\n| world | stage | episodes | baseline | DRL | UBRL | UBRL − baseline (one-sided 95% lower bound) | p (UBRL worse) |\n|---|---|---|---|---|---|---|---|\n".to_string();
    for f in files {
        let world = f
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .trim_start_matches("stages_")
            .to_string();
        let Some(rows) = read::<Vec<StageRow>>(&f)? else {
            continue;
        };
        let Some(l) = rows.iter().rev().find(|r| r.error.is_none()) else {
            continue;
        };
        if let (Some(d), Some(u), Some(pd)) = (&l.drl, &l.ubrl, l.ubrl_vs_baseline) {
            s += &format!(
                "| {world} | {} | {} | {} | {} | {} | {:+.1} pp ({:+.1}) | {:.3} |\n",
                l.frames,
                l.baseline.episodes,
                pct(l.baseline.success.rate),
                pct(d.success.rate),
                pct(u.success.rate),
                100.0 * pd.diff,
                100.0 * pd.lo95_one_sided,
                pd.p_worse
            );
        }
    }
    Ok(s)
}

/// `eval heldout` (file `heldout.json`): every world and remedy over every stage, with the goal's
/// test (no stage's one-sided 95% lower bound below −1 pp) and the gap to the better of the
/// baseline and the reference DQN.
fn remedies_section(run: &Path) -> Result<String> {
    let Some(h) = read::<crate::heldout::Heldout>(&run.join("heldout.json"))? else {
        return Ok(String::new());
    };
    let mut s = "\n## Held-out worlds and remedies (`eval heldout`)\n\nRemedies: ".to_string();
    let names: Vec<String> = h
        .remedies
        .iter()
        .map(|r| {
            format!(
                "`{}` (planner guard {}, variance ceiling {})",
                r.name,
                r.params.planner_guard,
                r.params.var_thres.map_or("off".into(), |v| v.to_string())
            )
        })
        .collect();
    s += &names.join(", ");
    s += ". The goal: in every held-out world, at every stage, the one-sided 95% lower bound of UBRL − baseline ≥ −1 pp.\n\n";
    s += &h.markdown();
    Ok(s)
}

pub fn write(run: &Path) -> Result<std::path::PathBuf> {
    let stages: Option<Vec<StageRow>> = read(&run.join("stages.json"))?;
    let p: Option<Sweep> = read(&run.join("sweep_p_thres.json"))?;
    let n: Option<Sweep> = read(&run.join("sweep_n_thres.json"))?;
    let cases: Option<Cases> = read(&run.join("cases.json"))?;
    let calib: Option<Vec<crate::calibrate::CalibRow>> = read(&run.join("calibrate.json"))?;
    let dev: Option<crate::deviations::Deviations> = read(&run.join("deviations.json"))?;
    let cl = claims(stages.as_deref(), p.as_ref(), n.as_ref(), cases.as_ref());
    let mut s = format!("# UBRL reproduction report: `{}`\n\n", run.display());
    s += "Every number below was measured from this run's stage checkpoints by `eval`; the paired\n";
    s += "comparisons use the same seeds for every policy. Rules for the claims are fixed in advance\n";
    s += "(see `eval/src/report.rs`): one-sided exact McNemar tests at 5%.\n\n";
    s += "## The paper's claims\n\n| # | claim | verdict | evidence |\n|---|---|---|---|\n";
    for c in &cl {
        s += &format!(
            "| {} | {} | **{}** | {} |\n",
            c.number,
            c.claim,
            c.verdict.word(),
            c.evidence
        );
    }
    if let Some(rows) = &stages {
        s += &stages_section(rows);
        s += &groups_section(rows);
    }
    s += &held_out_section(run)?;
    s += &remedies_section(run)?;
    for (sw, name) in [(&p, "p_thres"), (&n, "n_thres")] {
        s += &sw.as_ref().map(|sw| sweep_section(sw, name)).unwrap_or_default();
    }
    s += &cases.as_ref().map(cases_section).unwrap_or_default();
    s += &calib.as_deref().map(calibration_section).unwrap_or_default();
    s += &dev.as_ref().map(deviations_section).unwrap_or_default();
    let path = run.join("REPORT.md");
    files::write_atomic(&path, s.as_bytes())?;
    files::write_atomic(&run.join("claims.json"), &serde_json::to_vec_pretty(&cl)?)?;
    Ok(path)
}

/// The headline figures and the table of every stage.
fn stages_section(rows: &[StageRow]) -> String {
    let mut s = String::new();
    let ok: Vec<&StageRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    if let (Some(f), Some(l)) = (ok.first(), ok.last()) {
        let cross = ok
            .iter()
            .find(|r| r.drl.as_ref().unwrap().success.rate >= r.baseline.success.rate)
            .map(|r| format!("{} frames", r.frames))
            .unwrap_or_else(|| "never (at no evaluated stage)".to_string());
        s += &format!(
            "\n## Headline\n\n- baseline: {} ({} episodes)\n- UBRL: {} at the first stage ({} frames), {} at the last ({} frames)\n- DRL: {} → {}; first stage where DRL reaches the baseline: {}\n",
            pct(f.baseline.success.rate),
            f.baseline.episodes,
            pct(f.ubrl.as_ref().unwrap().success.rate),
            f.frames,
            pct(l.ubrl.as_ref().unwrap().success.rate),
            l.frames,
            pct(f.drl.as_ref().unwrap().success.rate),
            pct(l.drl.as_ref().unwrap().success.rate),
            cross
        );
    }
    s += "\n## Stages\n\n![success per stage](stages.png)\n\n| frames | baseline | DRL | UBRL | UBRL − baseline (one-sided 95% lower bound) | p (UBRL worse) | DRL activation |\n|---|---|---|---|---|---|---|\n";
    for r in rows {
        match (&r.drl, &r.ubrl, r.ubrl_vs_baseline) {
            (Some(d), Some(u), Some(pd)) => {
                let c = |x: &crate::Report| {
                    format!(
                        "{} [{:.1}, {:.1}]",
                        pct(x.success.rate),
                        100.0 * x.success.lo95,
                        100.0 * x.success.hi95
                    )
                };
                s += &format!(
                    "| {} | {} | {} | {} | {:+.1} pp ({:+.1}) | {:.3} | {} |\n",
                    r.frames,
                    c(&r.baseline),
                    c(d),
                    c(u),
                    100.0 * pd.diff,
                    100.0 * pd.lo95_one_sided,
                    pd.p_worse,
                    pct(r.ubrl_rl_share.unwrap_or(0.0))
                );
            }
            _ => {
                s += &format!(
                    "| {} | not evaluated: {} | | | | | |\n",
                    r.stage,
                    r.error.as_deref().unwrap_or("?")
                )
            }
        }
    }
    s
}

/// A threshold sweep: UBRL success and DRL activation per value.
fn sweep_section(sw: &Sweep, name: &str) -> String {
    let mut s = String::new();
    s += &format!(
        "\n## {name} sweep\n\n![success vs {name}](sweep_{name}.png) ![activation vs {name}](sweep_{name}_activation.png)\n\n| stage | {name} | UBRL success | UBRL − baseline | DRL activation | = baseline |\n|---|---|---|---|---|---|\n"
    );
    for r in &sw.rows {
        s += &format!(
            "| {} | {} | {} | {:+.1} pp | {} | {} |\n",
            r.frames,
            r.value,
            pct(r.ubrl.success.rate),
            100.0 * r.vs_baseline.diff,
            pct(r.rl_share),
            if r.identical_to_baseline { "yes" } else { "no" }
        );
    }

    s
}

/// The example state–action pairs: counts, mean Q and variance.
fn cases_section(c: &Cases) -> String {
    let mut s = String::new();
    s += "\n## Uncertainty of example cases\n\n![variance](cases_variance.png) ![counts](cases_counts.png)\n\n";
    for k in &c.cases {
        s += &format!("![{} case](cases_q_{}.png) ", k.name, k.name);
    }
    s += "\n\n| case | seed | decision | action | outcome (true value) | N_t (last stage) | mean Q | variance |\n|---|---|---|---|---|---|---|---|\n";
    for k in &c.cases {
        let l = k.stages.last().unwrap();
        s += &format!(
            "| {} | {} | {} | {} | {} ({}) | {} | {:.3} | {:.5} |\n",
            k.name,
            k.pair.seed,
            k.pair.step,
            k.pair.action,
            k.pair.outcome,
            k.pair.true_value,
            l.count,
            l.mean,
            l.variance
        );
    }
    s
}

/// Mean Q against the discounted return that followed.
fn calibration_section(rows: &[crate::calibrate::CalibRow]) -> String {
    let mut s = String::new();
    s += "\n## Q calibration\n\nMean Q of the action taken against the discounted return that followed \
          (`eval calibrate`), along baseline-driven and DRL-driven episodes.\n\n\
          ![reliability at the last stage](calibrate.png)\n\n\
          | frames | target | driver | success | mean Q | mean return | bias | RMSE | correlation |\n\
          |---|---|---|---|---|---|---|---|---|\n";
    for r in rows {
        for c in [&r.baseline, &r.drl] {
            s += &format!(
                "| {} | {} | {} | {} | {:.3} | {:.3} | {:+.3} | {:.3} | {:.2} |\n",
                r.frames,
                r.target_mode,
                c.policy.name(),
                pct(c.success_rate),
                c.mean_q,
                c.mean_return,
                c.bias,
                c.rmse,
                c.corr
            );
        }
    }
    s
}

/// One deviation from the baseline: mean Q against the sampled return.
fn deviations_section(d: &crate::deviations::Deviations) -> String {
    let mut s = String::new();
    s += &format!(
        "\n## One deviation\n\nAt stage {} ({} frames), every {} decisions of {} baseline episodes, each \
         action taken once and the baseline followed to the end (`eval deviations`): the heads' mean Q \
         against that sampled return.\n\n\
         | group | pairs | mean Q | sampled return | bias | correlation |\n|---|---|---|---|---|---|\n",
        d.stage, d.frames, d.every, d.episodes
    );
    for g in &d.groups {
        s += &format!(
            "| {} | {} | {:.3} | {:.3} | {:+.3} | {:.2} |\n",
            g.name, g.pairs, g.mean_q, g.mean_return, g.bias, g.corr
        );
    }
    s += &format!(
        "\nMean Q prefers another action than the baseline's at {} of {} states; that action's sampled \
         return is higher at {}, equal at {} and lower at {} (mean difference {:+.4}).\n",
        d.q_prefers_deviation, d.states, d.truly_better, d.equal, d.truly_worse, d.mean_gain
    );
    s
}
