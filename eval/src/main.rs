//! `eval`: evaluate driving policies on seeded episodes, dump the planner's candidates for one decision,
//! and benchmark the simulator. Flag parsing and output only; the work is in the `eval` library.

use algo::ubrl::UbrlParams;
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use eval::{run_parallel, Report};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "eval",
    version,
    about = "Evaluate UBRL driving policies on the T-junction scenario"
)]
struct Cli {
    /// Scenario config (TOML) for baseline, trajectories, bench and library; defaults are built in.
    /// Commands over a run's stages use the scenario the run recorded and refuse this flag.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum RulePolicy {
    /// The lattice planner: cheapest candidate that passes constant-velocity collision checks, else brake.
    Baseline,
    /// Privileged reference: checks candidates against the true future of a cloned world.
    Oracle,
    /// Hand-written reference: the baseline, but after 3.5 s stopped it accepts a candidate whose
    /// first predicted collision is more than 2 s away.
    Gap,
}

/// Seeds and threads of a paired evaluation (every policy runs the same episodes).
#[derive(clap::Args)]
struct PairedArgs {
    /// Episodes (default: 1000 in open traffic; every case once in the case world, whose first N
    /// follow an interleaved order covering every group).
    #[arg(long)]
    episodes: Option<usize>,
    /// Base seed; episode i uses a seed derived from it and i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

impl PairedArgs {
    /// (episodes, base seed, threads) for scenario `sc`, refusing an empty evaluation.
    fn checked(&self, sc: &sim::Scenario) -> Result<(usize, u64, usize)> {
        let episodes = eval::episodes_for(sc, self.episodes)?;
        Ok((episodes, self.seed, self.threads()))
    }

    /// `--threads`, or every core.
    fn threads(&self) -> usize {
        self.threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            .max(1)
    }
}

/// UBRL's thresholds: the flags of `algo::ubrl::UbrlParams`, its defaults, its one range check.
#[derive(clap::Args)]
struct UbrlArgs {
    /// P_o must exceed this.
    #[arg(long, default_value_t = UbrlParams::default().p_thres)]
    p_thres: f32,
    /// N_t(s, a_rl) and N_t(s, a_rb) must reach this.
    #[arg(long, default_value_t = UbrlParams::default().n_thres)]
    n_thres: u32,
    /// Deployment guard (beyond the paper): the RL action must also pass the planner's own
    /// collision check, as the baseline's does.
    #[arg(long)]
    planner_guard: bool,
    /// Ceiling on the heads' variance of Q(s, a_rl) (beyond the paper; off by default).
    #[arg(long)]
    var_thres: Option<f32>,
}

impl UbrlArgs {
    fn params(&self) -> Result<UbrlParams> {
        let p = UbrlParams {
            p_thres: self.p_thres,
            n_thres: self.n_thres,
            planner_guard: self.planner_guard,
            var_thres: self.var_thres,
        };
        p.validate()?;
        Ok(p)
    }
}

/// `eval heldout`'s flags.
#[derive(clap::Args)]
struct HeldoutArgs {
    #[arg(long)]
    run: PathBuf,
    /// Comma-separated worlds (see `stages --world`).
    #[arg(long, default_value = eval::HELD_OUT_DEFAULT)]
    worlds: String,
    /// Comma-separated UBRL settings: `none` (the paper's rule), `guard` (the planner guard),
    /// `var:V` (variance ceiling), combined with `+`.
    #[arg(long, default_value = "none,guard")]
    remedies: String,
    /// A reference run (e.g. a one-head plain DQN) whose last stage's greedy policy is scored on
    /// the same episodes.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Episodes (capped per library world at its size), base seed and threads, as everywhere.
    #[command(flatten)]
    paired: PairedArgs,
    /// The base thresholds the remedies modify.
    #[command(flatten)]
    ubrl: UbrlArgs,
    /// Write the JSON here instead of RUN/heldout.json (the CSV and Markdown go beside it).
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Success / collision / stuck rates of a rule-based policy over seeded episodes.
    Baseline {
        #[command(flatten)]
        paired: PairedArgs,
        #[arg(long, value_enum, default_value = "baseline")]
        policy: RulePolicy,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Dump the lattice candidates of one decision (the baseline drives until then).
    Trajectories {
        /// Episode seed (used as is, not derived).
        #[arg(long)]
        seed: u64,
        /// Decision index to dump (0 = the first decision).
        #[arg(long, default_value_t = 0)]
        step: u32,
        #[arg(long)]
        json: PathBuf,
    },
    /// Baseline, DRL and UBRL on the same seeds for every stage checkpoint of a run.
    Stages {
        /// Run folder (the one holding `stages/`).
        #[arg(long)]
        run: PathBuf,
        #[command(flatten)]
        paired: PairedArgs,
        #[command(flatten)]
        ubrl: UbrlArgs,
        /// Also write the table as JSON here (default: <run>/stages.json, or stages_<world>.json).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Where to evaluate, one world or a comma-separated list: `trained` (the run's own world),
        /// `open` (open traffic, same timing and observation), `open-attentive` (nobody ignores the
        /// ego), `jitter:SEED` (the case library with every vehicle moved ±2 m, ±1 m/s), `slow:KMH`
        /// (the library's drivers at that desired speed) or a case library file.
        #[arg(long, default_value = "trained")]
        world: String,
    },
    /// Every stage in several worlds (held-out ones, and `trained` for the library gain) with UBRL
    /// under several remedies on the same episodes; writes heldout.{json,csv,md}.
    Heldout(HeldoutArgs),
    /// The paired episodes whose outcome differs between UBRL and the baseline at one stage, every RL
    /// decision in them and its counterfactual (the rest of the episode by the baseline).
    Flips {
        #[arg(long)]
        run: PathBuf,
        /// Stage folder name, frame count or `last`.
        #[arg(long, default_value = "last")]
        stage: String,
        /// One world (see `stages --world`).
        #[arg(long, default_value = "trained")]
        world: String,
        #[command(flatten)]
        paired: PairedArgs,
        #[command(flatten)]
        ubrl: UbrlArgs,
        /// Lost episodes to draw as SVG strips.
        #[arg(long, default_value_t = 3)]
        draw: usize,
    },
    /// UBRL success and DRL activation over a range of p_thres or n_thres values, or of count-cell
    /// widths over other vehicles (vehicle_step, the stage's table re-binned), at one or more stages.
    Sweep {
        #[arg(long)]
        run: PathBuf,
        /// Stage folder name, frame count or `last`; repeat or comma-separate for several.
        #[arg(long, value_delimiter = ',', default_value = "last")]
        stage: Vec<String>,
        #[arg(long, value_enum)]
        param: eval::sweep::Param,
        /// Values to try (comma-separated); default 0,0.1,...,1 for p_thres, 0,10,...,100 for n_thres
        /// and 1,2,4 for vehicle_step.
        #[arg(long, value_delimiter = ',')]
        values: Vec<f64>,
        #[command(flatten)]
        paired: PairedArgs,
        /// The thresholds; the swept one is overridden.
        #[command(flatten)]
        ubrl: UbrlArgs,
    },
    /// Every stage's mean Q of the action taken against the discounted return that followed, along
    /// baseline-driven and DRL-driven episodes (bias, RMSE, correlation, reliability bins).
    Calibrate {
        #[arg(long)]
        run: PathBuf,
        #[command(flatten)]
        paired: PairedArgs,
    },
    /// The ensemble's values of the actions the baseline does not take, at one stage: along baseline
    /// episodes, every action is tried once from sampled states and followed by the baseline, and
    /// its discounted return compared with the heads' mean Q.
    Deviations {
        #[arg(long)]
        run: PathBuf,
        /// Stage folder name, frame count or `last`.
        #[arg(long, default_value = "last")]
        stage: String,
        /// Sample every this many decisions (each sample costs one rollout per action).
        #[arg(long, default_value_t = 5)]
        every: u32,
        #[command(flatten)]
        paired: PairedArgs,
    },
    /// Terminal state–action pairs with high, low and zero training counts, followed over the stages.
    Cases {
        #[arg(long)]
        run: PathBuf,
        /// Baseline episodes whose last states supply the terminal pairs.
        #[arg(long, default_value_t = 300)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Count threshold separating "low" from "high".
        #[arg(long, default_value_t = 40)]
        n_thres: u32,
    },
    /// Draw one episode as an SVG strip (snapshots, candidates, branch and variance per decision).
    Render {
        #[arg(long)]
        run: PathBuf,
        #[arg(long, default_value = "last")]
        stage: String,
        /// Episode seed (used as is, not derived).
        #[arg(long)]
        seed: u64,
        #[arg(long, value_enum, default_value = "ubrl")]
        policy: eval::render::RenderPolicy,
        #[command(flatten)]
        ubrl: UbrlArgs,
        /// Output SVG (a JSON with every recorded decision is written next to it).
        #[arg(long)]
        out: PathBuf,
    },
    /// The ten heads' Q-values, their mean and variance, and N_t for every action at one
    /// observation (the stage's normalised layout, comma-separated), at one stage.
    Q {
        #[arg(long)]
        run: PathBuf,
        /// Stage folder name, frame count or `last`.
        #[arg(long, default_value = "last")]
        stage: String,
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
        obs: Vec<f32>,
        /// Also write the values as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Write REPORT.md in the run folder: tables, plots and the paper's claims checked.
    Report {
        #[arg(long)]
        run: PathBuf,
    },
    /// Write the config's case library (jitter applied) as a library file, to edit or to pin.
    Library {
        #[arg(long)]
        out: PathBuf,
    },
    /// The paper's whole evaluation of a run, in the order `deploy/run-local.sh` and the
    /// containers run it: every stage, both threshold sweeps at the last stage, Q calibration, the
    /// value of one deviation, the uncertainty of example cases, one rendered episode, REPORT.md.
    Protocol {
        #[arg(long)]
        run: PathBuf,
        /// Episodes per evaluation, or `all` (every case once in the case world, 1000 in open
        /// traffic); deviations use a tenth (at least 10), cases this many (default 300).
        #[arg(long, env = "UBRL_EVAL_EPISODES", default_value = "all", value_parser = episodes_or_all)]
        episodes: EpisodesArg,
        /// Also evaluate every stage on the jittered library and in open traffic.
        #[arg(long)]
        held_out: bool,
        /// First wait (polling every 10 s) until the run's latest stage holds the frame budget it
        /// records: an orchestrator can start this beside the training.
        #[arg(long)]
        wait: bool,
        /// Start beside the training and evaluate every stage as it is written, in each world the
        /// protocol's `stages` steps evaluate, on worker threads at the lowest CPU priority (Linux
        /// SCHED_IDLE: they run only where training leaves a core idle); once the last stage holds
        /// the budget, run the protocol, whose steps reuse those episodes. Implies --wait.
        #[arg(long)]
        follow: bool,
    },
    /// Single-thread baseline decisions per second, planning and physics included.
    Bench {
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn load_scenario(path: Option<&Path>) -> Result<sim::Scenario> {
    let cfg = match path {
        Some(p) => files::load_scenario(p).with_context(|| format!("loading scenario config {}", p.display()))?,
        None => sim::Config::default(),
    };
    Ok(sim::Scenario::new(cfg))
}

/// The scenario a run's stages were trained in (from the first stage whose meta.json loads), in
/// `world`.
fn run_scenario(run: &Path, world: &eval::World) -> Result<sim::Scenario> {
    for dir in algo::stage::require_stage_dirs(run)? {
        if let Ok(meta) = algo::stage::Stage::load_meta(&dir) {
            return Ok(sim::Scenario::new(world.apply(&meta.scenario)?));
        }
    }
    bail!(
        "no stage under {} has a readable meta.json",
        run.join("stages").display()
    )
}

use eval::outputs::json as write_json;

fn progress(n: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(n as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} episodes, {per_sec}, eta {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn main() -> Result<()> {
    cli::default_sigpipe();
    dispatch(Cli::parse())
}

/// Block until `run`'s latest stage holds the budget its meta.json records, saying so every minute.
fn wait_for_budget(run: &Path) {
    let t0 = Instant::now();
    let mut said = None;
    loop {
        let last = algo::stage::stage_dirs(run)
            .last()
            .and_then(|d| algo::stage::Stage::load_meta(d).ok());
        if let Some(m) = &last {
            if m.frames >= m.run.frames {
                eprintln!(
                    "{}: the last stage holds the budget ({} frames)",
                    run.display(),
                    m.frames
                );
                return;
            }
        }
        let minute = t0.elapsed().as_secs() / 60;
        if said != Some(minute) {
            said = Some(minute);
            let at = last.map_or("no stage yet".to_string(), |m| {
                format!("stage at {} of {} frames", m.frames, m.run.frames)
            });
            eprintln!("waiting for {} to finish training ({at})", run.display());
        }
        std::thread::sleep(std::time::Duration::from_secs(10));
    }
}

/// `--episodes N` or `all` (each command's default).
#[derive(Clone, Copy, Debug)]
struct EpisodesArg(Option<usize>);

fn episodes_or_all(s: &str) -> Result<EpisodesArg, String> {
    match s {
        "all" => Ok(EpisodesArg(None)),
        _ => match s.parse::<usize>() {
            Ok(0) | Err(_) => Err(format!("{s:?}: give a positive number of episodes, or `all`")),
            Ok(n) => Ok(EpisodesArg(Some(n))),
        },
    }
}

/// `eval protocol`'s commands, as command lines of this binary (one parser, one meaning).
fn protocol_steps(run: &Path, episodes: Option<usize>, held_out: bool) -> Vec<Vec<String>> {
    let r = run.display().to_string();
    let ep = |n: Option<usize>| {
        n.map(|n| vec!["--episodes".to_string(), n.to_string()])
            .unwrap_or_default()
    };
    let cmd = |words: &[&str], extra: Vec<String>| {
        let mut v: Vec<String> = ["eval"].iter().chain(words).map(|w| w.to_string()).collect();
        v.extend(["--run".to_string(), r.clone()]);
        v.extend(extra);
        v
    };
    let mut steps = vec![cmd(&["stages"], ep(episodes))];
    if held_out {
        steps.push(cmd(&["stages", "--world", "jitter:1"], ep(episodes)));
        steps.push(cmd(&["stages", "--world", "open"], ep(Some(episodes.unwrap_or(1000)))));
    }
    steps.extend([
        cmd(
            &["sweep", "--param", "p_thres", "--values", "0,0.25,0.5,0.75,0.9,1"],
            ep(episodes),
        ),
        cmd(
            &["sweep", "--param", "n_thres", "--values", "0,10,40,100,1000"],
            ep(episodes),
        ),
        cmd(&["calibrate"], ep(episodes)),
        // One rollout per action from every 5th state: a tenth of the episodes keeps it short.
        cmd(&["deviations"], ep(Some(episodes.map_or(30, |e| (e / 10).max(10))))),
        cmd(&["cases"], ep(Some(episodes.unwrap_or(300)))),
        cmd(
            &["render", "--seed", "1", "--policy", "ubrl"],
            vec!["--out".into(), run.join("episode-seed1-ubrl.svg").display().to_string()],
        ),
        cmd(&["report"], vec![]),
    ]);
    steps
}

fn dispatch(cli: Cli) -> Result<()> {
    if let Cmd::Protocol {
        run,
        episodes,
        held_out,
        wait,
        follow,
    } = &cli.cmd
    {
        let start = match (*follow, *wait) {
            (true, _) => Start::Follow,
            (false, true) => Start::Wait,
            _ => Start::Now,
        };
        return protocol(cli.config.as_deref(), run, episodes.0, *held_out, start);
    }
    let uses_config = matches!(
        cli.cmd,
        Cmd::Baseline { .. } | Cmd::Trajectories { .. } | Cmd::Bench { .. } | Cmd::Library { .. }
    );
    if let (Some(p), false) = (&cli.config, uses_config) {
        bail!(
            "--config {} has no effect here: commands over a run's stages evaluate the scenario the run recorded (use --world for another)",
            p.display()
        );
    }
    let sc = load_scenario(cli.config.as_deref())?;
    match cli.cmd {
        Cmd::Baseline { paired, policy, json } => baseline(&sc, paired, policy, json),
        Cmd::Trajectories { seed, step, json } => trajectories(&sc, seed, step, &json),
        Cmd::Stages {
            run,
            paired,
            ubrl,
            json,
            world,
        } => stages_in(&run, &paired, &ubrl, json, &world),
        Cmd::Heldout(h) => heldout(&h),
        Cmd::Flips {
            run,
            stage,
            world,
            paired,
            ubrl,
            draw,
        } => flips(&run, &stage, &world, &paired, &ubrl, draw),
        Cmd::Sweep {
            run,
            stage,
            param,
            values,
            paired,
            ubrl,
        } => sweep(&run, &stage, param, values, &paired, &ubrl),
        Cmd::Calibrate { run, paired } => calibrate(&run, &paired),
        Cmd::Deviations {
            run,
            stage,
            every,
            paired,
        } => deviations(&run, stage, every, &paired),
        Cmd::Cases {
            run,
            episodes,
            seed,
            n_thres,
        } => {
            let c = eval::cases::cases(&run, episodes, seed, n_thres)?;
            print!("{}", c.render());
            println!("{}", eval::outputs::cases(&run, &c)?);
            Ok(())
        }
        Cmd::Render {
            run,
            stage,
            seed,
            policy,
            ubrl,
            out,
        } => render(&run, stage, seed, policy, ubrl, &out),
        Cmd::Q { run, stage, obs, json } => q(&run, stage, &obs, json),
        Cmd::Report { run } => report(&run),
        Cmd::Library { out } => library(&sc, &out),
        Cmd::Bench { seconds, json } => bench(&sc, seconds, json),
        Cmd::Protocol { .. } => unreachable!("handled above"),
    }
}

/// When `eval protocol` starts its steps.
#[derive(Clone, Copy, PartialEq)]
enum Start {
    Now,
    /// Once the last stage holds the budget.
    Wait,
    /// Then too, having evaluated every stage as it was written.
    Follow,
}

/// `eval protocol`: the paper's whole evaluation, one step after another.
fn protocol(config: Option<&Path>, run: &Path, episodes: Option<usize>, held_out: bool, start: Start) -> Result<()> {
    if let Some(p) = config {
        bail!(
            "--config {} has no effect on `protocol`: it evaluates the scenario the run recorded",
            p.display()
        );
    }
    let t0 = Instant::now();
    let steps = protocol_steps(run, episodes, held_out);
    match start {
        Start::Now => {}
        Start::Wait => wait_for_budget(run),
        Start::Follow => follow(run, &steps)?,
    }
    let t_steps = Instant::now();
    for args in steps {
        eprintln!("== {}", args.join(" "));
        let (step, t) = (
            Cli::try_parse_from(&args).with_context(|| format!("protocol step {args:?}"))?,
            Instant::now(),
        );
        dispatch(step).with_context(|| format!("`{}`", args.join(" ")))?;
        eprintln!("== {} took {:.1} s", args[1], t.elapsed().as_secs_f64());
    }
    let after = if start == Start::Now {
        String::new()
    } else {
        format!(" ({:.0} s of it after the last stage)", t_steps.elapsed().as_secs_f64())
    };
    println!(
        "evaluation took {:.0} s{after}; report: {}",
        t0.elapsed().as_secs_f64(),
        run.join("REPORT.md").display()
    );
    Ok(())
}

/// What `protocol --follow` evaluates: the `stages` steps' seeds and episodes, thresholds and worlds.
type StageEvals = Vec<(PairedArgs, UbrlParams, Vec<eval::World>)>;

/// One stage in every world of `evals` (the rows are dropped; `eval::memo` keeps the episodes).
fn follow_stage(run: &Path, dir: &Path, evals: &StageEvals) -> Result<()> {
    for (paired, params, worlds) in evals {
        for world in worlds {
            let sc = run_scenario(run, world)?;
            let (episodes, seed, threads) = paired.checked(&sc)?;
            let quiet = |_: &str| ProgressBar::hidden();
            eval::stages::evaluate_stage(dir, world, (episodes, seed, threads), *params, &quiet, None)
                .with_context(|| format!("following stage {} in world {}", dir.display(), world.label()))?;
        }
    }
    Ok(())
}

/// `protocol --follow`: until the run's last stage holds its budget, evaluate every stage written
/// so far that is not yet evaluated, in the worlds and with the arguments of the protocol's
/// `stages` steps (so those steps find the episodes in `eval::memo`), on idle-priority workers.
fn follow(run: &Path, steps: &[Vec<String>]) -> Result<()> {
    let mut evals: StageEvals = Vec::new();
    for args in steps {
        if let Cmd::Stages {
            paired, ubrl, world, ..
        } = Cli::try_parse_from(args)?.cmd
        {
            evals.push((
                paired,
                ubrl.params()?,
                eval::World::parse_list(&world).map_err(anyhow::Error::msg)?,
            ));
        }
    }
    let lowered = eval::idle_workers(true);
    if let Err(e) = &lowered {
        eprintln!("follow: worker threads keep their priority ({e})");
    }
    let (t0, mut done) = (Instant::now(), std::collections::BTreeSet::new());
    loop {
        // Read before evaluating, so the stage that holds the budget is evaluated before leaving.
        let dirs = algo::stage::stage_dirs(run);
        let finished = dirs
            .last()
            .and_then(|d| algo::stage::Stage::load_meta(d).ok())
            .is_some_and(|m| m.frames >= m.run.frames);
        let new: Vec<_> = dirs.iter().filter(|d| !done.contains(*d)).cloned().collect();
        for dir in &new {
            let t = Instant::now();
            follow_stage(run, dir, &evals)?;
            eprintln!(
                "follow: stage {} evaluated in {:.0} s, {} ({:.0} s since the start; {} evaluations remembered)",
                dir.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().to_string()),
                t.elapsed().as_secs_f64(),
                if finished {
                    "after training"
                } else {
                    "while training ran"
                },
                t0.elapsed().as_secs_f64(),
                eval::memo::len()
            );
            done.insert(dir.clone());
        }
        if finished {
            break;
        }
        std::thread::sleep(std::time::Duration::from_secs(5));
    }
    if lowered.is_ok() {
        eval::idle_workers(false).ok();
    }
    eprintln!("follow: the last stage holds the budget; the protocol's steps follow");
    Ok(())
}

fn trajectories(sc: &sim::Scenario, seed: u64, step: u32, json: &Path) -> Result<()> {
    let dump = eval::dump_trajectories(sc, seed, step)?;
    write_json(json, &dump)?;
    println!(
        "decision {} of seed {}: {} candidates, baseline picks {}; wrote {}",
        dump.step,
        seed,
        dump.candidates.len(),
        dump.baseline_action,
        json.display()
    );
    Ok(())
}

/// `eval stages` over one world or a list of them.
fn stages_in(run: &Path, paired: &PairedArgs, ubrl: &UbrlArgs, json: Option<PathBuf>, world: &str) -> Result<()> {
    let worlds = eval::World::parse_list(world).map_err(anyhow::Error::msg)?;
    if worlds.len() > 1 && json.is_some() {
        bail!("--json names one file; with several worlds each writes stages_<world>.json");
    }
    for w in &worlds {
        stages(run, paired, ubrl, json.clone(), w)?;
    }
    Ok(())
}

fn sweep(
    run: &Path,
    stage: &[String],
    param: eval::sweep::Param,
    values: Vec<f64>,
    paired: &PairedArgs,
    ubrl: &UbrlArgs,
) -> Result<()> {
    let (episodes, seed, threads) = paired.checked(&run_scenario(run, &eval::World::Trained)?)?;
    let values = if values.is_empty() {
        param.default_values()
    } else {
        values
    };
    let fixed = ubrl.params()?;
    let sw = eval::sweep::sweep(run, stage, param, &values, episodes, seed, threads, fixed, |w| {
        progress(episodes, w)
    })?;
    print!("{}", sw.render());
    println!("{}", eval::outputs::sweep(run, param, &sw)?);
    Ok(())
}

fn calibrate(run: &Path, paired: &PairedArgs) -> Result<()> {
    let (episodes, seed, threads) = paired.checked(&run_scenario(run, &eval::World::Trained)?)?;
    let rows = eval::calibrate::calibrate(run, episodes, seed, threads, |w| progress(episodes, w))?;
    print!("{}", eval::calibrate::render(&rows));
    println!("{}", eval::outputs::calibrate(run, &rows)?);
    Ok(())
}

fn deviations(run: &Path, stage: String, every: u32, paired: &PairedArgs) -> Result<()> {
    let (episodes, seed, threads) = paired.checked(&run_scenario(run, &eval::World::Trained)?)?;
    let dir = eval::sweep::resolve_stages(run, &[stage])?.remove(0);
    let pb = progress(episodes, "deviations");
    let d = eval::deviations::deviations(&dir, episodes, seed, every, threads, || pb.inc(1))?;
    pb.finish_and_clear();
    print!("{}", d.render());
    println!("{}", eval::outputs::deviations(run, &d)?);
    Ok(())
}

fn q(run: &Path, stage: String, obs: &[f32], json: Option<PathBuf>) -> Result<()> {
    let dir = eval::sweep::resolve_stages(run, &[stage])?.remove(0);
    let d = eval::q::q_at(&dir, obs)?;
    print!("{}", d.render());
    if let Some(p) = json {
        write_json(&p, &d)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

fn report(run: &Path) -> Result<()> {
    let p = eval::report::write(run)?;
    let head: Vec<String> = std::fs::read_to_string(&p)?
        .lines()
        .take(14)
        .map(String::from)
        .collect();
    print!("{}", head.join("\n"));
    println!("\nwrote {}", p.display());
    Ok(())
}

fn library(sc: &sim::Scenario, out: &Path) -> Result<()> {
    let Some(lib) = sc.library() else {
        bail!("the scenario is open traffic; set [scenario] kind = \"cases\" in --config");
    };
    files::write_atomic(out, lib.to_toml().as_bytes())?;
    println!("{} cases ({}); wrote {}", lib.cases.len(), lib.name, out.display());
    Ok(())
}

/// `eval baseline`: a rule policy on the paired seeds.
fn baseline(sc: &sim::Scenario, paired: PairedArgs, policy: RulePolicy, json: Option<PathBuf>) -> Result<()> {
    let (episodes, seed, threads) = paired.checked(sc)?;
    let name = match policy {
        RulePolicy::Baseline => "baseline",
        RulePolicy::Oracle => "oracle",
        RulePolicy::Gap => "gap",
    };
    let pb = progress(episodes, name);
    let t0 = Instant::now();
    let results = match policy {
        RulePolicy::Baseline => run_parallel(sc, seed, episodes, threads, || sim::Baseline, || pb.inc(1)),
        RulePolicy::Oracle => run_parallel(sc, seed, episodes, threads, || sim::Oracle, || pb.inc(1)),
        RulePolicy::Gap => run_parallel(sc, seed, episodes, threads, sim::GapRule::default, || pb.inc(1)),
    };
    pb.finish_and_clear();
    let report = Report::new(name, seed, &results, t0.elapsed().as_secs_f64()).grouped(sc, &results);
    print!("{}", report.render());
    if let Some(p) = json {
        write_json(&p, &report)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `eval stages`: baseline, DRL and UBRL at every stage of a run, paired.
fn stages(run: &Path, paired: &PairedArgs, ubrl: &UbrlArgs, json: Option<PathBuf>, world: &eval::World) -> Result<()> {
    let (episodes, seed, threads) = paired.checked(&run_scenario(run, world)?)?;
    let params = ubrl.params()?;
    let rows = eval::stages::evaluate(run, world, episodes, seed, threads, params, |what| {
        progress(episodes, what)
    })?;
    print!("{}", eval::stages::render(&rows));
    let wrote = eval::outputs::stages(run, world, json, &rows)?;
    let secs: Vec<f64> = rows.iter().filter_map(|r| r.eval_seconds).collect();
    if !secs.is_empty() {
        println!(
            "DRL + UBRL per stage: {:.1} s on average over {} episodes each ({threads} threads); baseline once: {:.1} s",
            secs.iter().sum::<f64>() / secs.len() as f64,
            episodes,
            rows[0].baseline.wall_time_s
        );
    }
    println!("{wrote}");
    Ok(())
}

/// `eval heldout`: every stage in several worlds under several remedies.
fn heldout(a: &HeldoutArgs) -> Result<()> {
    let worlds = eval::World::parse_list(&a.worlds).map_err(anyhow::Error::msg)?;
    let remedies = eval::heldout::parse_remedies(&a.remedies, a.ubrl.params()?)?;
    let plan = eval::heldout::Plan {
        worlds: &worlds,
        remedies: &remedies,
        episodes: a.paired.episodes,
        seed: a.paired.seed,
        threads: a.paired.threads(),
        reference: a.reference.as_deref(),
    };
    let h = eval::heldout::evaluate(&a.run, &plan, |w, n| progress(n, w), |line| eprintln!("{line}"))?;
    print!("{}", h.markdown());
    println!("{}", eval::outputs::heldout(&a.run, a.json.clone(), &h)?);
    Ok(())
}

/// `eval flips`: the flipped episodes of one stage in one world, with the worst few drawn.
fn flips(run: &Path, stage: &str, world: &str, paired: &PairedArgs, ubrl: &UbrlArgs, draw: usize) -> Result<()> {
    let world = eval::World::parse(world).map_err(anyhow::Error::msg)?;
    let sc = run_scenario(run, &world)?;
    let (episodes, seed, threads) = paired.checked(&sc)?;
    let dir = eval::sweep::resolve_stages(run, &[stage.to_string()])?.remove(0);
    let (name, st) = eval::load_stage(&dir)?;
    let params = ubrl.params()?;
    let pb = progress(episodes, "flips");
    let f = eval::flips::flips(
        &sc,
        (&st.net, &st.counts),
        &name,
        &world.label(),
        episodes,
        seed,
        threads,
        params,
        || pb.inc(1),
    )?;
    pb.finish_and_clear();
    let mut svgs = Vec::new();
    for key in f.worst(draw) {
        let rec = eval::render::record_in(&sc, &st, &name, key, eval::render::RenderPolicy::Ubrl, params)?;
        svgs.push((key, eval::render::svg(&rec, &sc.map)));
    }
    print!("{}", f.markdown().lines().take(12).collect::<Vec<_>>().join("\n"));
    println!("\n{}", eval::outputs::flips(run, &f, &world.suffix(), &svgs)?);
    Ok(())
}

/// `eval render`: one episode of a stage as an SVG storyboard and its JSON record.
fn render(
    run: &Path,
    stage: String,
    seed: u64,
    policy: eval::render::RenderPolicy,
    ubrl: UbrlArgs,
    out: &Path,
) -> Result<()> {
    let dir = eval::sweep::resolve_stages(run, &[stage])?.remove(0);
    let (name, st) = eval::load_stage(&dir)?;
    let rec = eval::render::record(&st, &name, seed, policy, ubrl.params()?)?;
    let sc = sim::Scenario::new(st.meta.scenario.clone());
    files::write_atomic(out, eval::render::svg(&rec, &sc.map).as_bytes())?;
    let json = out.with_extension("json");
    write_json(&json, &rec)?;
    let rl = rec.frames.iter().filter(|f| f.rl).count();
    println!(
        "seed {seed}: {} after {} decisions ({rl} by the RL branch); wrote {} and {}",
        rec.outcome,
        rec.frames.len(),
        out.display(),
        json.display()
    );
    Ok(())
}

/// `eval bench`: baseline decisions per second on one thread.
fn bench(sc: &sim::Scenario, seconds: f64, json: Option<PathBuf>) -> Result<()> {
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds must be positive, got {seconds}");
    }
    let b = eval::bench_decisions(sc, seconds);
    println!(
        "baseline decisions: {:.0} per second on one thread ({} decisions, {} episodes, {:.2} s)",
        b.decisions_per_s, b.decisions, b.episodes, b.seconds
    );
    if let Some(p) = json {
        write_json(&p, &b)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
