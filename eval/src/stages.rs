//! `eval stages`: baseline, DRL and UBRL on the same seeds at every stage checkpoint of a run.

use crate::calibrate::Driver;
use crate::stats::{paired, PairedDiff};
use crate::{memo, run_lockstep, Report, LOCKSTEP_SLOTS};
use algo::policy::{Ubrl, UbrlStats};
use algo::stage::Stage;
use algo::ubrl::UbrlParams;
use anyhow::{bail, Result};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageRow {
    pub stage: String,
    pub frames: u64,
    pub updates: u64,
    pub baseline: Report,
    pub drl: Option<Report>,
    pub ubrl: Option<Report>,
    /// Share of UBRL's decisions taken by the RL branch.
    pub ubrl_rl_share: Option<f64>,
    /// Share of UBRL's decisions where N_t(s, π_rb(s)) >= n_thres.
    pub rb_counted_share: Option<f64>,
    /// The count table: distinct cells, approximate bytes, and N_t queries per second (one thread,
    /// over observations of baseline episodes).
    pub count_cells: Option<usize>,
    pub count_memory_bytes: Option<usize>,
    pub count_queries_per_s: Option<f64>,
    /// Paired (same seeds) differences against the baseline, with exact McNemar p-values.
    pub ubrl_vs_baseline: Option<PairedDiff>,
    pub drl_vs_baseline: Option<PairedDiff>,
    /// Wall time (s) of this stage's DRL and UBRL evaluations together.
    pub eval_seconds: Option<f64>,
    /// Why this stage could not be evaluated, if it could not.
    pub error: Option<String>,
}

/// Every stage of `run` in `world`: the baseline once, DRL and UBRL per stage, all on the same
/// seeds. Episodes this process has already run (`memo`) are not run again.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    run: &Path,
    world: &crate::World,
    episodes: usize,
    seed: u64,
    threads: usize,
    params: UbrlParams,
    bar: impl Fn(&str) -> ProgressBar,
) -> Result<Vec<StageRow>> {
    let dirs = algo::stage::require_stage_dirs(run)?;
    // A stage that cannot be loaded still gets a row, with the baseline of the ones that could.
    let mut baseline: Option<Report> = None;
    let mut rows = Vec::new();
    for dir in dirs {
        let row = evaluate_stage(&dir, world, (episodes, seed, threads), params, &bar, baseline.as_ref())?;
        baseline = Some(row.baseline.clone());
        rows.push(row);
    }
    Ok(rows)
}

/// One stage's row (see [`evaluate`]); `(episodes, seed, threads)` as there. A stage that cannot be
/// loaded gives a row with its error and `last_baseline`.
pub fn evaluate_stage(
    dir: &Path,
    world: &crate::World,
    (episodes, seed, threads): (usize, u64, usize),
    params: UbrlParams,
    bar: &impl Fn(&str) -> ProgressBar,
    last_baseline: Option<&Report>,
) -> Result<StageRow> {
    let name = dir.file_name().unwrap().to_string_lossy().to_string();
    let loaded = Stage::load(dir).and_then(|s| memo::StageId::of(dir).map(|id| (s, id)).map_err(|e| e.to_string()));
    let (stage, id) = match loaded {
        Ok(s) => s,
        Err(e) => return Ok(unloadable(name, seed, last_baseline, e)),
    };
    let sc = match world.apply(&stage.meta.scenario) {
        Ok(c) => sim::Scenario::new(c),
        Err(e) => bail!("stage {name}: {e}"),
    };
    let report =
        |policy: &str, r: &memo::Ran| Report::new(policy, seed, &r.episodes, r.wall_s).grouped(&sc, &r.episodes);
    let sid = memo::ScenarioId::of(&sc.cfg);
    let base = report("baseline", &baseline((&sc, sid), seed, episodes, threads, bar));
    let drl = drl_episodes((&sc, sid), (&stage, &id), (episodes, seed, threads), || {
        bar(&format!("{name} drl"))
    });
    let ubrl = ubrl_episodes(
        (&sc, sid),
        (&stage, &id),
        params,
        (episodes, seed, threads),
        &bar(&format!("{name} ubrl")),
    );
    let (rl_share, rb_counted) = ubrl.ubrl_shares.expect("UBRL runs count their decisions");
    let (drl, ubrl_r) = (report("drl", &drl), report("ubrl", &ubrl));
    let base_succ = base.successes();
    Ok(StageRow {
        ubrl_vs_baseline: Some(paired(&ubrl_r.successes(), &base_succ)),
        drl_vs_baseline: Some(paired(&drl.successes(), &base_succ)),
        eval_seconds: Some(drl.wall_time_s + ubrl_r.wall_time_s),
        stage: name,
        frames: stage.meta.frames,
        updates: stage.meta.updates,
        baseline: base,
        drl: Some(drl),
        ubrl: Some(ubrl_r),
        ubrl_rl_share: Some(rl_share),
        rb_counted_share: Some(rb_counted),
        count_cells: Some(stage.counts.cells()),
        count_memory_bytes: Some(stage.counts.memory_bytes()),
        count_queries_per_s: Some(count_queries_per_s(&sc, &stage.counts)),
        error: None,
    })
}

/// The row of a stage that could not be loaded: its error, and the baseline of the last one that could.
fn unloadable(stage: String, seed: u64, last_baseline: Option<&Report>, error: String) -> StageRow {
    StageRow {
        stage,
        frames: 0,
        updates: 0,
        baseline: last_baseline
            .cloned()
            .unwrap_or_else(|| Report::new("baseline", seed, &[], 0.0)),
        drl: None,
        ubrl: None,
        ubrl_rl_share: None,
        rb_counted_share: None,
        count_cells: None,
        count_memory_bytes: None,
        count_queries_per_s: None,
        ubrl_vs_baseline: None,
        drl_vs_baseline: None,
        eval_seconds: None,
        error: Some(error),
    }
}

/// The baseline's episodes in `sc` (`sid` its id; remembered per scenario, episode count and seed).
pub fn baseline(
    (sc, sid): (&sim::Scenario, memo::ScenarioId),
    seed: u64,
    episodes: usize,
    threads: usize,
    bar: &impl Fn(&str) -> ProgressBar,
) -> std::sync::Arc<memo::Ran> {
    memo::run(memo::Key::new(sid, memo::Policy::Baseline, episodes, seed), || {
        // Its states are kept for `eval calibrate`, which scores every stage along them.
        let t = std::time::Instant::now();
        let pb = bar("baseline");
        let (r, states) = crate::calibrate::run_baseline_logged(sc, seed, (episodes, threads), || pb.inc(1));
        pb.finish_and_clear();
        memo::Ran {
            episodes: r,
            wall_s: t.elapsed().as_secs_f64(),
            ubrl_shares: None,
            trace: Some(memo::Trace::States(states)),
        }
    })
    .0
}

/// DRL's episodes at one stage (remembered per scenario, stage, count and seed); `bar` makes the
/// progress bar when they are run.
fn drl_episodes(
    (sc, sid): (&sim::Scenario, memo::ScenarioId),
    (stage, id): (&Stage, &memo::StageId),
    (episodes, seed, threads): (usize, u64, usize),
    bar: impl FnOnce() -> ProgressBar,
) -> std::sync::Arc<memo::Ran> {
    let key = memo::Key::new(sid, memo::Policy::Drl(id.clone()), episodes, seed);
    memo::run(key, || {
        // Recorded as `eval calibrate` drives DRL, which then scores the stage along these episodes.
        let t = std::time::Instant::now();
        let pb = bar();
        let (r, q) =
            crate::calibrate::run_recorded(sc, &stage.net, Driver::Drl, seed, (episodes, threads), || pb.inc(1));
        pb.finish_and_clear();
        memo::Ran {
            episodes: r,
            wall_s: t.elapsed().as_secs_f64(),
            ubrl_shares: None,
            trace: Some(memo::Trace::QTaken(q)),
        }
    })
    .0
}

/// UBRL's episodes at one stage (remembered per scenario, stage, parameters, count and seed), with
/// its decision shares; `pb` shows progress when they are run.
pub fn ubrl_episodes(
    (sc, sid): (&sim::Scenario, memo::ScenarioId),
    (stage, id): (&Stage, &memo::StageId),
    params: UbrlParams,
    (episodes, seed, threads): (usize, u64, usize),
    pb: &ProgressBar,
) -> std::sync::Arc<memo::Ran> {
    let key = memo::Key::new(sid, memo::Policy::ubrl(id.clone(), &params), episodes, seed);
    let (r, remembered) = memo::run(key, || {
        memo::Ran::timed(|| {
            let (r, stats) = run_ubrl(sc, stage, params, seed, episodes, threads, pb);
            (r, Some((stats.rl_share(), stats.rb_counted_share())))
        })
    });
    if remembered {
        pb.finish_and_clear();
    }
    r
}

/// UBRL with `params` on `episodes` seeded episodes, with its decision counters.
pub fn run_ubrl(
    sc: &sim::Scenario,
    stage: &Stage,
    params: UbrlParams,
    seed: u64,
    episodes: usize,
    threads: usize,
    pb: &ProgressBar,
) -> (Vec<sim::EpisodeSummary>, UbrlStats) {
    let stats = UbrlStats::default();
    let r = run_lockstep(
        sc,
        seed,
        episodes,
        threads,
        LOCKSTEP_SLOTS,
        || {
            let mut p = Ubrl::new(&stage.net, &stage.counts, params);
            p.stats = Some(&stats);
            p
        },
        || pb.inc(1),
    );
    pb.finish_and_clear();
    (r, stats)
}

/// N_t lookups per second on one thread, over the observations of a few baseline episodes.
fn count_queries_per_s(sc: &sim::Scenario, counts: &algo::counts::TrainCounts) -> f64 {
    let mut states = Vec::new();
    for i in 0..5 {
        let mut ep = sc.episode(sc.episode_key(0xc0, i));
        loop {
            let mut o = Vec::new();
            ep.observation(&mut o);
            let a = ep.baseline_action();
            states.push((o, a));
            if ep.step(a).expect("baseline actions are valid").outcome.is_some() {
                break;
            }
        }
    }
    let t = std::time::Instant::now();
    let mut n = 0u64;
    let mut sink = 0u64;
    while t.elapsed() < std::time::Duration::from_millis(200) {
        for (o, a) in &states {
            sink = sink.wrapping_add(counts.count(o, *a) as u64);
            n += 1;
        }
    }
    std::hint::black_box(sink);
    n as f64 / t.elapsed().as_secs_f64()
}

pub fn render(rows: &[StageRow]) -> String {
    let mut s = String::from(
        "stage      frames   updates  baseline           drl                ubrl               UBRL-base (lo95, p_worse)  RL share  N_t(s,a_rb)>=n  cells  queries/s\n",
    );
    let cell = |r: &Report| {
        format!(
            "{:5.1}% [{:4.1},{:5.1}]",
            100.0 * r.success.rate,
            100.0 * r.success.lo95,
            100.0 * r.success.hi95
        )
    };
    for r in rows {
        match (&r.drl, &r.ubrl, &r.error) {
            (Some(d), Some(u), None) => {
                s += &format!(
                    "{:<9} {:>7} {:>9}  {}  {}  {}  {}  {:6.1}%  {:13.1}%  {:>6}  {:>9.0}\n",
                    r.stage,
                    r.frames,
                    r.updates,
                    cell(&r.baseline),
                    cell(d),
                    cell(u),
                    r.ubrl_vs_baseline
                        .map(|p| format!(
                            "{:+5.1}pp ({:+5.1}, {:.3})    ",
                            100.0 * p.diff,
                            100.0 * p.lo95_one_sided,
                            p.p_worse
                        ))
                        .unwrap_or_else(|| format!("{:26}", "")),
                    100.0 * r.ubrl_rl_share.unwrap_or(0.0),
                    100.0 * r.rb_counted_share.unwrap_or(0.0),
                    r.count_cells.unwrap_or(0),
                    r.count_queries_per_s.unwrap_or(0.0)
                )
            }
            _ => {
                s += &format!(
                    "{:<9} not evaluated: {}\n",
                    r.stage,
                    r.error.as_deref().unwrap_or("unknown")
                )
            }
        }
    }
    s
}

/// The table as CSV (one row per evaluated stage).
pub fn csv(rows: &[StageRow]) -> String {
    let mut s = String::from(
        "stage,frames,updates,baseline_success,baseline_lo95,baseline_hi95,drl_success,drl_lo95,drl_hi95,drl_collision,drl_stuck,ubrl_success,ubrl_lo95,ubrl_hi95,ubrl_collision,ubrl_stuck,ubrl_minus_baseline,ubrl_minus_baseline_lo95,p_ubrl_worse,p_ubrl_better,drl_minus_baseline,ubrl_drl_activation,rb_counted_share,count_cells,count_memory_bytes\n",
    );
    for r in rows {
        let (Some(d), Some(u), Some(pu), Some(pd)) = (&r.drl, &r.ubrl, r.ubrl_vs_baseline, r.drl_vs_baseline) else {
            continue;
        };
        let b = &r.baseline;
        s += &format!(
            "{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{:.4},{:.4},{:.4},{},{}\n",
            r.stage,
            r.frames,
            r.updates,
            b.success.rate,
            b.success.lo95,
            b.success.hi95,
            d.success.rate,
            d.success.lo95,
            d.success.hi95,
            d.collision.rate,
            d.stuck.rate,
            u.success.rate,
            u.success.lo95,
            u.success.hi95,
            u.collision.rate,
            u.stuck.rate,
            pu.diff,
            pu.lo95_one_sided,
            pu.p_worse,
            pu.p_better,
            pd.diff,
            r.ubrl_rl_share.unwrap_or(0.0),
            r.rb_counted_share.unwrap_or(0.0),
            r.count_cells.unwrap_or(0),
            r.count_memory_bytes.unwrap_or(0),
        );
    }
    s
}

/// The paper's "planning success rate at different training stages" figure.
pub fn chart(rows: &[StageRow]) -> crate::plot::Chart {
    use crate::plot::{Chart, Series};
    let ok: Vec<&StageRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    let pick = |f: &dyn Fn(&StageRow) -> &Report| -> Series {
        Series::new(
            &f(ok[0]).policy,
            ok.iter().map(|r| (r.frames as f64, f(r).success.rate)).collect(),
        )
        .with_intervals(ok.iter().map(|r| (f(r).success.lo95, f(r).success.hi95)).collect())
    };
    let mut series = Vec::new();
    if !ok.is_empty() {
        let mut b = pick(&|r| &r.baseline).dashed();
        b.intervals = None;
        series.push(b);
        series.push(pick(&|r| r.drl.as_ref().unwrap()));
        series.push(pick(&|r| r.ubrl.as_ref().unwrap()));
    }
    Chart {
        title: "Success rate at each training stage (95% Wilson intervals)".into(),
        x_label: "collected frames".into(),
        y_label: "success rate".into(),
        y_range: Some((0.0, 1.0)),
        series,
    }
}
