//! `eval sweep`: UBRL's success and DRL activation as one threshold (p_thres or n_thres) varies, at one
//! or several stages, on the same seeds as the baseline (the paper's p_thres and n_thres figures); or
//! as the count cells over other vehicles widen (`vehicle_step`, the stage's table re-binned).

use crate::plot::{Chart, Series};
use crate::stats::{paired, PairedDiff};
use crate::Report;
use algo::ubrl::UbrlParams;
use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Param {
    /// The vote share P_o must exceed this.
    #[value(name = "p_thres")]
    PThres,
    /// N_t(s, a_rl) and N_t(s, a_rb) must reach this.
    #[value(name = "n_thres")]
    NThres,
    /// The stage's count table re-binned with other vehicles' cells this many times wider
    /// (`[counts] vehicle_step`; a multiple of the table's own that divides its bins).
    #[value(name = "vehicle_step")]
    VehicleStep,
}

impl Param {
    pub fn name(self) -> &'static str {
        match self {
            Param::PThres => "p_thres",
            Param::NThres => "n_thres",
            Param::VehicleStep => "vehicle_step",
        }
    }

    /// The values swept when none are given: 0, 0.1, ..., 1; 0, 10, ..., 100; 1, 2, 4.
    pub fn default_values(self) -> Vec<f64> {
        match self {
            Param::PThres => (0..=10).map(|i| i as f64 / 10.0).collect(),
            Param::NThres => (0..=10).map(|i| 10.0 * i as f64).collect(),
            Param::VehicleStep => vec![1.0, 2.0, 4.0],
        }
    }

    /// `base` with this parameter set to `v`; rejects values the rule cannot take.
    pub fn apply(self, base: UbrlParams, v: f64) -> Result<UbrlParams> {
        let mut p = base;
        match self {
            Param::PThres => p.p_thres = v as f32,
            Param::NThres => {
                if !(v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64) {
                    bail!("n_thres must be a non-negative integer, got {v}");
                }
                p.n_thres = v as u32;
            }
            // Checked against the stage's table when it is re-binned.
            Param::VehicleStep => {
                if !(v >= 1.0 && v.fract() == 0.0 && v <= 1000.0) {
                    bail!("vehicle_step must be an integer in 1..=1000, got {v}");
                }
            }
        }
        p.validate()?;
        Ok(p)
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepRow {
    pub stage: String,
    pub frames: u64,
    pub value: f64,
    pub ubrl: Report,
    /// DRL activation proportion: share of decisions taken by the RL branch.
    pub rl_share: f64,
    pub vs_baseline: PairedDiff,
    /// Every episode followed exactly the baseline's trajectory (same simulator state hash).
    pub identical_to_baseline: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Sweep {
    pub param: Param,
    pub episodes: usize,
    pub base_seed: u64,
    /// The fixed value of the other threshold.
    pub fixed: UbrlParams,
    pub baseline: Report,
    pub rows: Vec<SweepRow>,
    /// The values run together on the same episodes (`fork`), per stage.
    #[serde(default)]
    pub shared: Vec<SharedRun>,
}

/// Values of one stage run together: the trajectories stepped against one run per value.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SharedRun {
    pub stage: String,
    pub values: Vec<f64>,
    pub episodes: usize,
    /// Trajectories stepped (`episodes` if every value agreed at every step).
    pub trajectories: usize,
    /// Wall time of the shared run (each of its rows reports this time).
    pub wall_s: f64,
}

/// Resolve `--stage` values: a stage folder name (`00020000`), a frame count (`20000`), or `last`.
pub fn resolve_stages(run: &Path, wanted: &[String]) -> Result<Vec<PathBuf>> {
    let dirs = algo::stage::require_stage_dirs(run)?;
    let mut out = Vec::new();
    for w in wanted {
        let found = if w == "last" {
            dirs.last().cloned()
        } else {
            let frames: Option<u64> = w.parse().ok();
            dirs.iter()
                .find(|d| {
                    let n = d.file_name().unwrap().to_string_lossy().to_string();
                    n == *w || (frames.is_some() && n.parse::<u64>().ok() == frames)
                })
                .cloned()
        };
        match found {
            Some(d) => out.push(d),
            None => bail!(
                "no stage {w:?} under {} (have: {})",
                run.join("stages").display(),
                dirs.iter()
                    .map(|d| d.file_name().unwrap().to_string_lossy().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
pub fn sweep(
    run: &Path,
    stages: &[String],
    param: Param,
    values: &[f64],
    episodes: usize,
    seed: u64,
    threads: usize,
    fixed: UbrlParams,
    bar: impl Fn(&str) -> ProgressBar,
) -> Result<Sweep> {
    if values.is_empty() {
        bail!("--values needs at least one value");
    }
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let params: Vec<UbrlParams> = values.iter().map(|&v| param.apply(fixed, v)).collect::<Result<_>>()?;
    let dirs = resolve_stages(run, stages)?;
    let mut baseline: Option<(Report, std::sync::Arc<crate::memo::Ran>)> = None;
    let (mut rows, mut shared) = (Vec::new(), Vec::new());
    for dir in dirs {
        let (name, mut stage) = crate::load_stage(&dir)?;
        let id = crate::memo::StageId::of(&dir).with_context(|| format!("reading stage {name}"))?;
        let trained_counts = stage.counts.clone();
        let sc = sim::Scenario::new(stage.meta.scenario.clone());
        let sid = crate::memo::ScenarioId::of(&sc.cfg);
        let (base, base_run) = baseline.get_or_insert_with(|| {
            let r = crate::stages::baseline((&sc, sid), seed, episodes, threads, &bar);
            (
                Report::new("baseline", seed, &r.episodes, r.wall_s).grouped(&sc, &r.episodes),
                r,
            )
        });
        let base_succ = base.successes();
        if param != Param::VehicleStep {
            let pb = bar(&format!("{name} {} together", param.name()));
            let run = fork_missing(
                (&sc, sid),
                (&stage, &id),
                values,
                &params,
                (episodes, seed, threads),
                &pb,
            );
            shared.extend(run.map(|r| SharedRun {
                stage: name.clone(),
                ..r
            }));
        }
        for (&v, &p) in values.iter().zip(&params) {
            let pb = bar(&format!("{name} {}={v}", param.name()));
            let r = if param == Param::VehicleStep {
                stage.counts = trained_counts
                    .coarsened(v as u32)
                    .with_context(|| format!("re-binning the count table of stage {name}"))?;
                // Re-binned counts are not the stage's: run, not remembered.
                std::sync::Arc::new(crate::memo::Ran::timed(|| {
                    let (r, stats) = crate::stages::run_ubrl(&sc, &stage, p, seed, episodes, threads, &pb);
                    (r, Some((stats.rl_share(), stats.rb_counted_share())))
                }))
            } else {
                crate::stages::ubrl_episodes((&sc, sid), (&stage, &id), p, (episodes, seed, threads), &pb)
            };
            let rl_share = r.ubrl_shares.expect("UBRL runs count their decisions").0;
            let identical = r.episodes.iter().zip(&base_run.episodes).all(|(e, b)| e.hash == b.hash);
            let ubrl = Report::new("ubrl", seed, &r.episodes, r.wall_s).grouped(&sc, &r.episodes);
            rows.push(SweepRow {
                stage: name.clone(),
                frames: stage.meta.frames,
                value: v,
                vs_baseline: paired(&ubrl.successes(), &base_succ),
                ubrl,
                rl_share,
                identical_to_baseline: identical,
            });
        }
    }
    Ok(Sweep {
        param,
        episodes,
        base_seed: seed,
        fixed,
        baseline: baseline.unwrap().0,
        rows,
        shared,
    })
}

/// The UBRL runs of `params` (the sweep's `values`) this process does not remember yet, run
/// together on the same episodes (`fork`: the shared steps once) and remembered, so the sweep's
/// rows find them. `None` when fewer than two are missing (a row then runs its own).
fn fork_missing(
    (sc, sid): (&sim::Scenario, crate::memo::ScenarioId),
    (stage, id): (&algo::stage::Stage, &crate::memo::StageId),
    values: &[f64],
    params: &[UbrlParams],
    (episodes, seed, threads): (usize, u64, usize),
    pb: &ProgressBar,
) -> Option<SharedRun> {
    let key = |p: &UbrlParams| crate::memo::Key::new(sid, crate::memo::Policy::ubrl(id.clone(), p), episodes, seed);
    let (mut missing, mut missing_values): (Vec<UbrlParams>, Vec<f64>) = (Vec::new(), Vec::new());
    for (p, &v) in params.iter().zip(values) {
        if !crate::memo::has(&key(p)) && !missing.contains(p) {
            missing.push(*p);
            missing_values.push(v);
        }
    }
    if missing.len() < 2 {
        pb.finish_and_clear();
        return None;
    }
    pb.set_length((episodes * missing.len()) as u64);
    let t = std::time::Instant::now();
    let slots = crate::LOCKSTEP_SLOTS;
    let f = crate::fork::run_ubrl_forked(
        sc,
        (&stage.net, &stage.counts),
        &missing,
        seed,
        episodes,
        threads,
        slots,
        |k| pb.inc(k as u64),
    );
    pb.finish_and_clear();
    let wall_s = t.elapsed().as_secs_f64();
    for (p, m) in missing.iter().zip(f.members) {
        let ubrl_shares = Some(m.shares());
        crate::memo::remember(
            key(p),
            crate::memo::Ran {
                episodes: m.episodes,
                wall_s,
                ubrl_shares,
                trace: None,
            },
        );
    }
    Some(SharedRun {
        stage: String::new(),
        values: missing_values,
        episodes,
        trajectories: f.trajectories,
        wall_s,
    })
}

impl Sweep {
    pub fn render(&self) -> String {
        let mut s = format!(
            "{} sweep over {} episodes (baseline {:.1}% [{:.1}, {:.1}])\nstage      {:>8}  ubrl success          UBRL-base (lo95)   DRL activation  = baseline\n",
            self.param.name(),
            self.episodes,
            100.0 * self.baseline.success.rate,
            100.0 * self.baseline.success.lo95,
            100.0 * self.baseline.success.hi95,
            self.param.name()
        );
        for r in &self.rows {
            s += &format!(
                "{:<9}  {:>8}  {:5.1}% [{:4.1},{:5.1}]  {:+5.1}pp ({:+5.1})  {:13.1}%  {}\n",
                r.stage,
                r.value,
                100.0 * r.ubrl.success.rate,
                100.0 * r.ubrl.success.lo95,
                100.0 * r.ubrl.success.hi95,
                100.0 * r.vs_baseline.diff,
                100.0 * r.vs_baseline.lo95_one_sided,
                100.0 * r.rl_share,
                if r.identical_to_baseline { "yes" } else { "no" }
            );
        }
        for r in &self.shared {
            s += &format!(
                "{}: values {:?} ran together on the same {} episodes: {} trajectories stepped instead of {} ({:.1} s; their rows report this time)\n",
                r.stage,
                r.values,
                r.episodes,
                r.trajectories,
                r.episodes * r.values.len(),
                r.wall_s
            );
        }
        s
    }

    pub fn csv(&self) -> String {
        let mut s = format!(
            "stage,frames,{},ubrl_success,ubrl_lo95,ubrl_hi95,ubrl_collision,ubrl_stuck,drl_activation,ubrl_minus_baseline,ubrl_minus_baseline_lo95,identical_to_baseline\n",
            self.param.name()
        );
        for r in &self.rows {
            s += &format!(
                "{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{}\n",
                r.stage,
                r.frames,
                r.value,
                r.ubrl.success.rate,
                r.ubrl.success.lo95,
                r.ubrl.success.hi95,
                r.ubrl.collision.rate,
                r.ubrl.stuck.rate,
                r.rl_share,
                r.vs_baseline.diff,
                r.vs_baseline.lo95_one_sided,
                r.identical_to_baseline
            );
        }
        s
    }

    fn stages(&self) -> Vec<String> {
        let mut v: Vec<String> = self.rows.iter().map(|r| r.stage.clone()).collect();
        v.dedup();
        v
    }

    /// Success vs the parameter (one line per stage, the baseline dashed) and DRL activation vs the
    /// parameter.
    pub fn charts(&self) -> (Chart, Chart) {
        let mut succ = Vec::new();
        let mut act = Vec::new();
        for st in self.stages() {
            let rows: Vec<&SweepRow> = self.rows.iter().filter(|r| r.stage == st).collect();
            let label = format!("UBRL at {} frames", rows[0].frames);
            succ.push(
                Series::new(&label, rows.iter().map(|r| (r.value, r.ubrl.success.rate)).collect()).with_intervals(
                    rows.iter()
                        .map(|r| (r.ubrl.success.lo95, r.ubrl.success.hi95))
                        .collect(),
                ),
            );
            act.push(Series::new(
                &label,
                rows.iter().map(|r| (r.value, r.rl_share)).collect(),
            ));
        }
        let (lo, hi) = self.rows.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| {
            (a.min(r.value), b.max(r.value))
        });
        succ.push(
            Series::new(
                "baseline",
                vec![(lo, self.baseline.success.rate), (hi, self.baseline.success.rate)],
            )
            .dashed(),
        );
        let (t1, t2, x) = match self.param {
            Param::PThres => (
                "UBRL success rate vs p_thres",
                "DRL activation proportion vs p_thres",
                "p_thres",
            ),
            Param::NThres => (
                "UBRL success rate vs n_thres",
                "DRL activation proportion vs n_thres",
                "n_thres",
            ),
            Param::VehicleStep => (
                "UBRL success rate vs vehicle count-cell width",
                "DRL activation proportion vs vehicle count-cell width",
                "vehicle_step (cells of bins/step over other vehicles)",
            ),
        };
        (
            Chart {
                title: t1.into(),
                x_label: x.into(),
                y_label: "success rate".into(),
                y_range: Some((0.0, 1.0)),
                series: succ,
            },
            Chart {
                title: t2.into(),
                x_label: x.into(),
                y_label: "share of decisions by the RL branch".into(),
                y_range: None,
                series: act,
            },
        )
    }
}
