//! Evaluation library: run seeded episodes in parallel, summarise outcomes with confidence intervals,
//! and benchmark the simulator. The `eval` binary is a thin wrapper over this.

pub mod calibrate;
pub mod cases;
pub mod curves;
pub mod deviations;
pub mod flips;
pub mod fork;
pub mod heldout;
pub mod memo;
pub mod outputs;
pub mod plot;
pub mod q;
pub mod render;
pub mod report;
pub mod stages;
pub mod stats;
pub mod sweep;

use serde::{Deserialize, Serialize};
use sim::{run_episode, BatchPolicy, Episode, EpisodeSummary, Outcome, Policy, Scenario};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// A stage folder's name and the stage it holds; the error names the stage.
pub fn load_stage(dir: &std::path::Path) -> anyhow::Result<(String, algo::stage::Stage)> {
    use anyhow::Context;
    let name = dir
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().to_string());
    let stage = algo::stage::Stage::load(dir)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("loading stage {name}"))?;
    Ok((name, stage))
}

/// How many episodes one evaluation of `sc` runs: `requested`, or by default 1000 in open traffic
/// and every case once in the case world (where more than the library would repeat cases).
pub fn episodes_for(sc: &Scenario, requested: Option<usize>) -> anyhow::Result<usize> {
    let n = sc.n_cases();
    match requested {
        Some(0) => anyhow::bail!("--episodes must be at least 1"),
        Some(e) if n > 0 && e > n => {
            anyhow::bail!("--episodes {e} exceeds the case library ({n} cases); one evaluation runs each case once")
        }
        Some(e) => Ok(e),
        None if n > 0 => Ok(n),
        None => Ok(1000),
    }
}

/// The world a run's stages are evaluated in: the one they trained in, or a held-out one.
#[derive(Clone, Debug, PartialEq)]
pub enum World {
    Trained,
    /// The trained case library with every vehicle jittered by this seed.
    Jitter(u64),
    /// Open traffic with the trained timing, observation and planner.
    Open,
    /// Open traffic in which every driver yields to the ego (nobody ignores it).
    OpenAttentive,
    /// The trained case library with its drivers' desired speed set to this many km/h.
    Slow(u32),
    /// A case library file (`eval library --out`, edited): its cases and driver replace the
    /// trained world's, with the trained timing, observation and planner.
    File(PathBuf),
}

/// The held-out worlds `eval heldout` evaluates by default (issue 25's list).
pub const HELD_OUT_DEFAULT: &str = "jitter:1,jitter:2,open,open-attentive,slow:25";

impl World {
    /// Parse `trained`, `open`, `open-attentive`, `jitter:SEED`, `slow:KMH` or a library file's path.
    pub fn parse(s: &str) -> Result<World, String> {
        let expected = "expected trained, open, open-attentive, jitter:SEED, slow:KMH or a case library file";
        match s {
            "trained" => return Ok(World::Trained),
            "open" => return Ok(World::Open),
            "open-attentive" => return Ok(World::OpenAttentive),
            _ => {}
        }
        if let Some(v) = s.strip_prefix("jitter:") {
            return v
                .parse()
                .map(World::Jitter)
                .map_err(|_| format!("bad world {s:?}: jitter needs an integer seed"));
        }
        if let Some(v) = s.strip_prefix("slow:") {
            return match v.parse::<u32>() {
                Ok(k) if (2..=144).contains(&k) => Ok(World::Slow(k)),
                _ => Err(format!("bad world {s:?}: slow needs a desired speed in 2..=144 km/h")),
            };
        }
        let p = PathBuf::from(s.strip_prefix("file:").unwrap_or(s));
        if p.is_file() {
            return Ok(World::File(p));
        }
        Err(format!("unknown world {s:?} (no such file either): {expected}"))
    }

    /// Parse a comma-separated list, refusing duplicates (their outputs would overwrite each other).
    pub fn parse_list(s: &str) -> Result<Vec<World>, String> {
        let mut v: Vec<World> = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let w = World::parse(part)?;
            if v.iter().any(|u| u.suffix() == w.suffix()) {
                return Err(format!("world {part:?} is listed twice"));
            }
            v.push(w);
        }
        if v.is_empty() {
            return Err("no world given".into());
        }
        Ok(v)
    }

    /// Short name for output files (`stages_open.json`) and tables.
    pub fn suffix(&self) -> String {
        match self {
            World::Trained => String::new(),
            World::Jitter(s) => format!("_jitter{s}"),
            World::Open => "_open".into(),
            World::OpenAttentive => "_open_attentive".into(),
            World::Slow(k) => format!("_slow{k}"),
            World::File(p) => {
                let stem = p
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                let clean: String = stem
                    .chars()
                    .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
                    .collect();
                format!("_file_{clean}")
            }
        }
    }

    /// The world's name in tables (`open`, `jitter:1`, `file:cases.toml`).
    pub fn label(&self) -> String {
        match self {
            World::Trained => "trained".into(),
            World::Jitter(s) => format!("jitter:{s}"),
            World::Open => "open".into(),
            World::OpenAttentive => "open-attentive".into(),
            World::Slow(k) => format!("slow:{k}"),
            World::File(p) => format!("file:{}", p.display()),
        }
    }

    /// This world applied to a run's recorded scenario config (validated: a library file's bad
    /// entry is named).
    pub fn apply(&self, cfg: &sim::Config) -> anyhow::Result<sim::Config> {
        use anyhow::Context;
        let mut c = cfg.clone();
        let need_cases = |c: &sim::Config, w: &str| {
            if c.scenario.kind != sim::WorldKind::Cases {
                anyhow::bail!("--world {w} needs a run trained on the case library");
            }
            Ok(())
        };
        match self {
            World::Trained => {}
            World::Jitter(seed) => {
                need_cases(&c, "jitter")?;
                c.scenario.jitter = Some(*seed);
            }
            World::Open => c.scenario.kind = sim::WorldKind::Open,
            World::OpenAttentive => {
                c.scenario.kind = sim::WorldKind::Open;
                c.traffic.ignore_ego_prob = sim::config::Range(0.0, 0.0);
            }
            World::Slow(kmh) => {
                need_cases(&c, "slow")?;
                let mut lib = c.scenario.library().expect("a case world has a library");
                lib.driver.desired_speed = *kmh as f64 / 3.6;
                lib.name = format!("{} drivers at {kmh} km/h", lib.name);
                c.scenario.cases = Some(lib);
                c.scenario.jitter = None;
            }
            World::File(p) => {
                let text =
                    std::fs::read_to_string(p).with_context(|| format!("reading case library {}", p.display()))?;
                let lib = sim::CaseLibrary::from_toml(&text)
                    .map_err(|e| anyhow::anyhow!("case library {}: {e}", p.display()))?;
                c.scenario.kind = sim::WorldKind::Cases;
                c.scenario.library = p.display().to_string();
                c.scenario.cases = Some(lib);
                c.scenario.jitter = None;
            }
        }
        c.validate().with_context(|| format!("world {}", self.label()))?;
        Ok(c)
    }
}

/// Whether worker threads started from now on lower themselves to SCHED_IDLE ([`idle_workers`]).
static IDLE_WORKERS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Make the evaluation worker threads this process starts from now on run at the lowest CPU
/// priority (Linux SCHED_IDLE: the scheduler gives them a core only when nothing else wants it),
/// or, with `false`, at the normal one again. The policy is per thread, and workers live for one
/// evaluation, so switching back needs no privilege. Checked on a scratch thread first: `Err` (and
/// nothing changed) where the platform or a sandbox refuses it.
pub fn idle_workers(on: bool) -> Result<(), String> {
    if on {
        std::thread::spawn(lower_to_idle)
            .join()
            .map_err(|_| "the priority probe panicked".to_string())??;
    }
    IDLE_WORKERS.store(on, Ordering::Relaxed);
    Ok(())
}

/// Put the calling thread under SCHED_IDLE.
fn lower_to_idle() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let p = libc::sched_param { sched_priority: 0 };
        // SAFETY: a plain system call on the calling thread (0) with a valid parameter.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &p) } == 0 {
            return Ok(());
        }
        Err(format!("SCHED_IDLE refused: {}", std::io::Error::last_os_error()))
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("SCHED_IDLE is Linux's".into())
    }
}

/// The first thing every evaluation worker does (see [`idle_workers`]).
pub(crate) fn worker_priority() {
    if IDLE_WORKERS.load(Ordering::Relaxed) {
        // Checked by `idle_workers`; a refusal now only leaves this worker at normal priority.
        let _ = lower_to_idle();
    }
}

/// Run `episodes` seeded episodes on `threads` worker threads. `make_policy` builds one policy per
/// worker; `on_done` is called after every finished episode (progress reporting). Results come back in
/// episode order, so two policies evaluated with the same base seed are paired episode by episode.
pub fn run_parallel<P: Policy>(
    sc: &Scenario,
    base_seed: u64,
    episodes: usize,
    threads: usize,
    make_policy: impl Fn() -> P + Sync,
    on_done: impl Fn() + Sync,
) -> Vec<EpisodeSummary> {
    par_indexed(
        episodes,
        threads,
        make_policy,
        |policy, i| run_episode(sc, sc.episode_key(base_seed, i as u64), policy),
        on_done,
    )
}

/// `job(&mut state, i)` for every `i < n` on `threads` scoped workers pulling indices from one
/// counter, each with its own `state` from `make_state`; `on_done` after every job. Results are
/// stored by index, so the thread count never changes them.
pub fn par_indexed<S, T: Send>(
    n: usize,
    threads: usize,
    make_state: impl Fn() -> S + Sync,
    job: impl Fn(&mut S, usize) -> T + Sync,
    on_done: impl Fn() + Sync,
) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                worker_priority();
                let mut state = make_state();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = job(&mut state, i);
                    out.lock().unwrap()[i] = Some(r);
                    on_done();
                }
            });
        }
    });
    in_order(out)
}

/// Episodes each worker of [`run_lockstep`] steps together: enough rows that the network's weights
/// are read once for many states, few enough that a worker's batch stays in cache.
pub const LOCKSTEP_SLOTS: usize = 32;

/// [`run_parallel`] for a [`BatchPolicy`]: each worker keeps up to `slots` episodes in flight, asks
/// the policy for all their actions at once, steps them, and starts the next seed wherever one ends.
/// Because a batch policy decides for each episode as it would alone, the results are the same as
/// `run_parallel`'s, episode by episode, in the same order.
pub fn run_lockstep<P: BatchPolicy>(
    sc: &Scenario,
    base_seed: u64,
    episodes: usize,
    threads: usize,
    slots: usize,
    make_policy: impl Fn() -> P + Sync,
    on_done: impl Fn() + Sync,
) -> Vec<EpisodeSummary> {
    let next = AtomicUsize::new(0);
    let out = Mutex::new(vec![None; episodes]);
    let start = |i: usize| (i < episodes).then(|| (i, sc.episode(sc.episode_key(base_seed, i as u64))));
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                worker_priority();
                let mut policy = make_policy();
                let (mut ids, mut eps): (Vec<usize>, Vec<Episode>) = (0..slots.max(1))
                    .map_while(|_| start(next.fetch_add(1, Ordering::Relaxed)))
                    .unzip();
                let mut actions = Vec::new();
                while !eps.is_empty() {
                    policy.act_batch(&mut eps, &mut actions);
                    assert_eq!(actions.len(), eps.len(), "one action per episode");
                    let mut k = 0;
                    while k < eps.len() {
                        let info = eps[k].step(actions[k]).expect("policies return valid actions");
                        let Some(outcome) = info.outcome else {
                            k += 1;
                            continue;
                        };
                        out.lock().unwrap()[ids[k]] = Some(eps[k].summary(outcome));
                        on_done();
                        match start(next.fetch_add(1, Ordering::Relaxed)) {
                            Some((i, ep)) => {
                                (ids[k], eps[k]) = (i, ep);
                                k += 1;
                            }
                            None => {
                                // This slot's action is consumed; keep the rest aligned with theirs.
                                ids.remove(k);
                                eps.remove(k);
                                actions.remove(k);
                            }
                        }
                    }
                }
            });
        }
    });
    in_order(out)
}

/// Every episode's result, in episode order (each worker filled its own slots).
fn in_order<T>(out: Mutex<Vec<Option<T>>>) -> Vec<T> {
    out.into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .collect()
}

/// A rate with its 95% Wilson interval.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Rate {
    pub count: usize,
    pub rate: f64,
    pub lo95: f64,
    pub hi95: f64,
}

impl Rate {
    pub fn new(count: usize, n: usize) -> Rate {
        let (lo95, hi95) = stats::wilson(count, n, 1.959963984540054);
        Rate {
            count,
            rate: if n > 0 { count as f64 / n as f64 } else { 0.0 },
            lo95,
            hi95,
        }
    }
}

/// The letter `Report::outcomes` uses for an outcome.
pub fn outcome_letter(o: Outcome) -> char {
    match o {
        Outcome::Success => 'S',
        Outcome::Collision => 'C',
        Outcome::Stuck => 'K',
        Outcome::Timeout => 'T',
    }
}

/// Outcome breakdown of one policy over a set of episodes.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    pub policy: String,
    pub episodes: usize,
    pub base_seed: u64,
    pub success_rate: f64,
    pub collision_rate: f64,
    /// Stuck includes episodes that hit the time limit (`timeouts`).
    pub stuck_rate: f64,
    pub success: Rate,
    pub collision: Rate,
    pub stuck: Rate,
    pub timeouts: usize,
    pub mean_steps: f64,
    pub mean_success_time_s: f64,
    pub wall_time_s: f64,
    /// One letter per episode in seed order (`S` success, `C` collision, `K` stuck, `T` time limit),
    /// so paired comparisons can be recomputed from the JSON alone.
    pub outcomes: String,
    /// `sim::digest` of the episodes' state hashes in seed order (hex): the same seeds driven the same
    /// way anywhere (the Python package included) give the same digest.
    #[serde(default)]
    pub hash_digest: String,
    /// In the case world, the outcomes per case group (vehicle count), smallest first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub groups: Vec<GroupRate>,
}

/// One case group's outcomes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupRate {
    /// Vehicles per case in this group.
    pub vehicles: usize,
    pub episodes: usize,
    pub success: usize,
    pub collision: usize,
    pub stuck: usize,
}

impl GroupRate {
    pub fn success_rate(&self) -> f64 {
        self.success as f64 / self.episodes.max(1) as f64
    }
}

/// Outcomes of `results` per case group of `sc` (empty in open traffic).
pub fn by_group(sc: &Scenario, results: &[EpisodeSummary]) -> Vec<GroupRate> {
    let mut out: Vec<GroupRate> = Vec::new();
    for r in results {
        let Some(g) = sc.case_group(r.seed) else {
            return Vec::new();
        };
        let i = match out.iter().position(|x| x.vehicles == g) {
            Some(i) => i,
            None => {
                out.push(GroupRate {
                    vehicles: g,
                    episodes: 0,
                    success: 0,
                    collision: 0,
                    stuck: 0,
                });
                out.len() - 1
            }
        };
        let x = &mut out[i];
        x.episodes += 1;
        match r.outcome {
            Outcome::Success => x.success += 1,
            Outcome::Collision => x.collision += 1,
            _ => x.stuck += 1,
        }
    }
    out.sort_by_key(|x| x.vehicles);
    out
}

impl Report {
    pub fn new(policy: &str, base_seed: u64, results: &[EpisodeSummary], wall_time_s: f64) -> Report {
        let n = results.len();
        let count = |f: &dyn Fn(Outcome) -> bool| results.iter().filter(|r| f(r.outcome)).count();
        let success = Rate::new(count(&|o| o == Outcome::Success), n);
        let collision = Rate::new(count(&|o| o == Outcome::Collision), n);
        let stuck = Rate::new(count(&|o| o.is_stuck()), n);
        let succ_times: Vec<f64> = results
            .iter()
            .filter(|r| r.outcome == Outcome::Success)
            .map(|r| r.sim_time)
            .collect();
        Report {
            policy: policy.to_string(),
            episodes: n,
            base_seed,
            success_rate: success.rate,
            collision_rate: collision.rate,
            stuck_rate: stuck.rate,
            success,
            collision,
            stuck,
            timeouts: count(&|o| o == Outcome::Timeout),
            // `+ 0.0`: an empty float sum is −0.0, which would print as "-0.0 s".
            mean_steps: results.iter().map(|r| r.steps as f64).sum::<f64>() / n.max(1) as f64 + 0.0,
            mean_success_time_s: succ_times.iter().sum::<f64>() / succ_times.len().max(1) as f64 + 0.0,
            wall_time_s,
            outcomes: results.iter().map(|r| outcome_letter(r.outcome)).collect(),
            hash_digest: format!("{:016x}", sim::digest(results.iter().map(|r| r.hash))),
            groups: Vec::new(),
        }
    }

    /// The same report with its per-group breakdown in `sc` (a no-op in open traffic).
    pub fn grouped(mut self, sc: &Scenario, results: &[EpisodeSummary]) -> Report {
        self.groups = by_group(sc, results);
        self
    }

    /// Per-episode successes in seed order.
    pub fn successes(&self) -> Vec<bool> {
        self.outcomes.chars().map(|c| c == 'S').collect()
    }

    /// A human-readable table.
    pub fn render(&self) -> String {
        let line = |name: &str, r: &Rate| {
            format!(
                "  {name:<10} {:>6.1}%  [{:>5.1}%, {:>5.1}%]  ({} of {})\n",
                100.0 * r.rate,
                100.0 * r.lo95,
                100.0 * r.hi95,
                r.count,
                self.episodes
            )
        };
        let mut s = format!(
            "policy {} over {} episodes (base seed {}), 95% Wilson intervals\n",
            self.policy, self.episodes, self.base_seed
        );
        s += &line("success", &self.success);
        s += &line("collision", &self.collision);
        s += &line("stuck", &self.stuck);
        s += &format!(
            "  ({} of the stuck hit the time limit; mean {:.1} decisions per episode, successes take {:.1} s; {:.1} s wall)\n",
            self.timeouts, self.mean_steps, self.mean_success_time_s, self.wall_time_s
        );
        for g in &self.groups {
            s += &format!(
                "  {} vehicle{:<2} {:>6.1}% success, {} collision, {} stuck of {}\n",
                g.vehicles,
                if g.vehicles == 1 { "" } else { "s" },
                100.0 * g.success_rate(),
                g.collision,
                g.stuck,
                g.episodes
            );
        }
        s
    }
}

/// The planner's view of one decision, for inspection and cross-checks.
#[derive(Clone, Debug, Serialize)]
pub struct TrajectoryDump {
    pub seed: u64,
    pub step: u32,
    pub time_s: f64,
    pub ego: EgoDump,
    pub npcs: Vec<NpcDump>,
    pub baseline_action: usize,
    pub candidates: Vec<sim::planner::Candidate>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EgoDump {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    pub s: f64,
    pub d: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct NpcDump {
    pub id: u32,
    pub route: &'static str,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    pub ignores_ego: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("episode {seed} ended ({outcome:?}) at decision {at}, before decision {wanted}")]
    EndedEarly {
        seed: u64,
        outcome: Outcome,
        at: u32,
        wanted: u32,
    },
}

/// Drive episode `seed` with the baseline up to decision `step`, then dump that decision's lattice.
pub fn dump_trajectories(sc: &Scenario, seed: u64, step: u32) -> Result<TrajectoryDump, EvalError> {
    let mut ep = sc.episode(seed);
    while ep.steps < step {
        let a = ep.baseline_action();
        let info = ep.step(a).expect("baseline actions are valid");
        if let Some(outcome) = info.outcome {
            return Err(EvalError::EndedEarly {
                seed,
                outcome,
                at: ep.steps,
                wanted: step,
            });
        }
    }
    let plan = ep.plan().clone();
    let w = &ep.world;
    Ok(TrajectoryDump {
        seed,
        step,
        time_s: w.time,
        ego: EgoDump {
            x: w.ego.x,
            y: w.ego.y,
            yaw: w.ego.yaw,
            v: w.ego.v,
            s: w.ego.s,
            d: w.ego.d,
        },
        npcs: w
            .npcs
            .iter()
            .map(|n| NpcDump {
                id: n.id,
                route: w.map.routes[n.route].name,
                x: n.x,
                y: n.y,
                yaw: n.yaw,
                v: n.v,
                ignores_ego: n.driver.ignores_ego,
            })
            .collect(),
        baseline_action: plan.baseline_action,
        candidates: plan.candidates,
    })
}

/// Result of the simulator benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct Bench {
    pub decisions_per_s: f64,
    pub decisions: u64,
    pub episodes: u64,
    pub seconds: f64,
}

/// Run baseline episodes on this thread for about `seconds` and count decisions (planning, collision
/// checking and physics all included; episode construction too).
pub fn bench_decisions(sc: &Scenario, seconds: f64) -> Bench {
    let t0 = std::time::Instant::now();
    let (mut decisions, mut episodes) = (0u64, 0u64);
    while t0.elapsed().as_secs_f64() < seconds {
        let r = run_episode(sc, sc.episode_key(0xbe9c, episodes), &mut sim::Baseline);
        decisions += r.steps as u64;
        episodes += 1;
    }
    let secs = t0.elapsed().as_secs_f64();
    Bench {
        decisions_per_s: decisions as f64 / secs,
        decisions,
        episodes,
        seconds: secs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use algo::counts::{CountConfig, TrainCounts};
    use algo::net::{Ensemble, NetConfig, TrainConfig};
    use algo::policy::{Drl, Ubrl};

    /// `idle_workers(true)` puts the workers of the evaluations that follow under SCHED_IDLE, and
    /// `false` brings later ones back to the normal policy.
    #[cfg(target_os = "linux")]
    #[test]
    fn idle_workers_run_at_idle_priority_until_switched_back() {
        // SAFETY: a plain system call about the calling thread.
        let policies = || par_indexed(4, 2, || (), |_, _| unsafe { libc::sched_getscheduler(0) }, || {});
        idle_workers(true).expect("SCHED_IDLE is open to every thread on Linux");
        let lowered = policies();
        idle_workers(false).unwrap();
        let normal = policies();
        assert!(lowered.iter().all(|&p| p == libc::SCHED_IDLE), "{lowered:?}");
        assert!(normal.iter().all(|&p| p == libc::SCHED_OTHER), "{normal:?}");
    }

    /// p_thres = 1 is the baseline, episode for episode, in every world `eval heldout` knows, with
    /// every remedy on; and a library file with a bad entry is refused by that entry.
    #[test]
    fn p_thres_one_is_the_baseline_in_every_world() {
        let mut cfg = sim::Config::default();
        cfg.scenario.kind = sim::WorldKind::Cases;
        (cfg.sim.decision_dt, cfg.sim.substeps) = (0.5, 5);
        let dir = std::env::temp_dir().join(format!("ubrl-eval-worlds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut lib = sim::CaseLibrary::paper();
        lib.cases.truncate(30);
        lib.driver.desired_speed = 6.0;
        let file = dir.join("mine.toml");
        std::fs::write(&file, lib.to_toml()).unwrap();
        let net_cfg = algo::config::RunConfig {
            hidden: 32,
            ..Default::default()
        }
        .net_config(&cfg);
        let net = Ensemble::new(net_cfg, TrainConfig::default(), 5).unwrap();
        let counts = TrainCounts::new(CountConfig::default(), cfg.obs_dim()).unwrap();
        let shut = UbrlParams {
            p_thres: 1.0,
            n_thres: 0,
            planner_guard: true,
            var_thres: Some(0.01),
        };
        let worlds = World::parse_list(&format!(
            "trained,jitter:1,open,open-attentive,slow:25,{}",
            file.display()
        ))
        .unwrap();
        let mut hashes = std::collections::HashSet::new();
        for w in &worlds {
            let sc = Scenario::new(w.apply(&cfg).unwrap());
            let base = run_parallel(&sc, 0, 8, 2, || sim::Baseline, || {});
            let ubrl = run_lockstep(&sc, 0, 8, 2, 4, || Ubrl::new(&net, &counts, shut), || {});
            assert_eq!(base, ubrl, "world {}", w.label());
            hashes.insert(sim::digest(base.iter().map(|r| r.hash)));
        }
        assert_eq!(hashes.len(), worlds.len(), "every world is a different world");
        // The file world really is the file's: 30 cases with its driver.
        let sc = Scenario::new(World::File(file.clone()).apply(&cfg).unwrap());
        assert_eq!(sc.n_cases(), 30);
        assert!(World::parse("slow:0").is_err() && World::parse("jitter:x").is_err());
        assert!(World::parse_list("open,open").unwrap_err().contains("twice"));
        // A bad entry is named: case 2's vehicle off the road.
        lib.cases[2].vehicles[0].offset = 1e6;
        std::fs::write(&file, lib.to_toml()).unwrap();
        let e = format!("{:#}", World::File(file.clone()).apply(&cfg).unwrap_err());
        assert!(e.contains("case 2") && e.contains("off the road"), "{e}");
        std::fs::write(&file, "[[case]]\nvehicle = 3\n").unwrap();
        let e = format!("{:#}", World::File(file.clone()).apply(&cfg).unwrap_err());
        assert!(e.contains("mine.toml"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_report_without_successes_prints_no_negative_zero() {
        let r = EpisodeSummary {
            seed: 1,
            outcome: Outcome::Collision,
            steps: 3,
            sim_time: 1.5,
            hash: 0,
        };
        let rep = Report::new("x", 0, &[r], 0.0);
        assert_eq!(rep.mean_success_time_s.to_bits(), 0f64.to_bits());
        assert!(!rep.render().contains("-0.0"), "{}", rep.render());
    }
    use algo::ubrl::UbrlParams;

    /// Lockstep evaluation must give every episode exactly the result it has alone, whatever else
    /// shares its batch: same outcomes, lengths and final simulator states, in seed order.
    #[test]
    fn lockstep_matches_one_episode_at_a_time() {
        let scfg = sim::Config::default();
        let sc = Scenario::new(scfg.clone());
        let cfg = NetConfig {
            heads: 10,
            hidden: 64,
            obs_dim: scfg.obs_dim(),
            n_actions: scfg.n_actions(),
            input_affine: algo::net::identity_input(),
            prior_scale: 0.0,
            prior_hidden: algo::net::PRIOR_HIDDEN,
        };
        // Untrained heads disagree and prefer arbitrary actions, so the episodes differ from the
        // baseline's and end at different times (slots refill out of order).
        let net = Ensemble::new(cfg, TrainConfig::default(), 3).unwrap();
        let counts = TrainCounts::new(CountConfig::default(), scfg.obs_dim()).unwrap();
        let (n, seed) = (24, 5);
        let drl_seq = run_parallel(&sc, seed, n, 1, || Drl::new(&net), || {});
        let drl_lock = run_lockstep(&sc, seed, n, 2, 5, || Drl::new(&net), || {});
        assert_eq!(drl_seq, drl_lock);
        let params = UbrlParams {
            p_thres: 0.0,
            n_thres: 0,
            ..Default::default()
        };
        let ubrl_seq = run_parallel(&sc, seed, n, 1, || Ubrl::new(&net, &counts, params), || {});
        let ubrl_lock = run_lockstep(&sc, seed, n, 1, 7, || Ubrl::new(&net, &counts, params), || {});
        assert_eq!(ubrl_seq, ubrl_lock);
        // The planner guard reads each slot's own plan in a batch.
        let guarded = params.guarded();
        let g_seq = run_parallel(&sc, seed, n, 1, || Ubrl::new(&net, &counts, guarded), || {});
        let g_lock = run_lockstep(&sc, seed, n, 2, 7, || Ubrl::new(&net, &counts, guarded), || {});
        assert_eq!(g_seq, g_lock);
        assert_ne!(g_seq, ubrl_seq, "the guard refused some RL actions");
        let base = run_parallel(&sc, seed, n, 1, || sim::Baseline, || {});
        assert_ne!(ubrl_seq, base, "the learned policies really acted");
        let steps: Vec<u32> = drl_lock.iter().map(|r| r.steps).collect();
        assert!(steps.iter().any(|&s| s != steps[0]), "episodes end at different times");
    }
}
