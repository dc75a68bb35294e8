//! The chaos run: one distributed run (the replay service, the learner, an iceoryx2 actor and a
//! gRPC actor) under seeded random faults — SIGKILL, SIGTERM or a few seconds of SIGSTOP to a
//! random process, which is then restarted — and an audit of what survived: every stream's
//! numbers in the replay's final snapshot (no gap, no number stored twice), each cleanly stopped
//! actor's own account against them, updates due against done and the recorded shortfall, every
//! stage loadable, `eval stages`, and nothing left behind.
//!
//! `tests/tests/chaos.rs` runs it briefly; `deploy/chaos.sh SEED [SECONDS]` as long as asked.

use crate::cluster::{lost_in, strs, Cluster};
use crate::Proc;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

/// What to run.
#[derive(Clone, Debug)]
pub struct ChaosOptions {
    pub seed: u64,
    /// The run's frame budget (decisions the actors collect).
    pub frames: u64,
    /// Faults to inject, spread over 5–65% of the budget.
    pub faults: usize,
    /// A stage every this many frames.
    pub stage_every: u64,
    /// Print each fault as it happens (the script's progress).
    pub verbose: bool,
}

impl ChaosOptions {
    pub fn validate(&self) -> Result<(), String> {
        if self.faults < 1 || self.faults > 10_000 {
            return Err(format!("faults must be in 1..=10000, got {}", self.faults));
        }
        if self.frames < 2_000 || self.frames > 10_000_000 {
            return Err(format!("frames must be in 2000..=10000000, got {}", self.frames));
        }
        if self.stage_every < 500 || self.stage_every > self.frames {
            return Err(format!("stage_every must be in 500..=frames, got {}", self.stage_every));
        }
        Ok(())
    }

    /// The run config: small and fast, with room for every transition (nothing is evicted, so the
    /// final snapshot holds every stream whole).
    fn run_toml(&self) -> String {
        format!(
            "seed = {}\nframes = {}\nstage_every = {}\nlearning_starts = 300\ncapacity = {}\nbatch_size = 128\nhidden = 32\n",
            self.seed % 1_000_000,
            self.frames,
            self.stage_every,
            2 * self.frames + 10_000
        )
    }
}

/// A process of the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Target {
    Replay,
    Learner,
    /// Actor 0, over iceoryx2 shared memory.
    IpcActor,
    /// Actor 1, over the gRPC `Push` stream.
    GrpcActor,
}

impl Target {
    const ALL: [Target; 4] = [Target::Replay, Target::Learner, Target::IpcActor, Target::GrpcActor];

    pub fn name(self) -> &'static str {
        match self {
            Target::Replay => "replay",
            Target::Learner => "learner",
            Target::IpcActor => "iceoryx2 actor",
            Target::GrpcActor => "grpc actor",
        }
    }
}

/// What is done to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Kill,
    Term,
    /// SIGSTOP, then SIGCONT after this many milliseconds.
    Stop(u64),
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Kill => "SIGKILL",
            Kind::Term => "SIGTERM",
            Kind::Stop(_) => "SIGSTOP",
        }
    }
}

/// One planned fault: at `at` inserted frames, `kind` to `target`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    pub at: u64,
    pub target: Target,
    pub kind: Kind,
}

/// The seed's faults, in order: one per slot of the budget from 5% to 65%, at a random point of
/// its slot (so they never bunch up), each a random kind to a random process. The last third is
/// left free: faults take wall time (a stop lasts seconds, a restart must come up) while the
/// actors keep collecting, and a fault must land before the run ends.
pub fn schedule(seed: u64, frames: u64, faults: usize) -> Vec<Fault> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..faults)
        .map(|i| {
            let slot = (i as f64 + rng.gen_range(0.0..1.0)) / faults as f64;
            let kind = match rng.gen_range(0..3) {
                0 => Kind::Kill,
                1 => Kind::Term,
                _ => Kind::Stop(rng.gen_range(500..2_500)),
            };
            Fault {
                at: (frames as f64 * (0.05 + 0.6 * slot)) as u64,
                target: Target::ALL[rng.gen_range(0..4)],
                kind,
            }
        })
        .collect()
}

/// What the run did and what survived it (the script's JSON line).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ChaosReport {
    pub seed: u64,
    pub faults: usize,
    /// Faults planned but not injected because the run had already ended (a budget too small for
    /// the schedule; the check fails).
    pub faults_skipped: u64,
    /// Most frames a fault landed after its planned point (the driver was busy with the last).
    pub max_lag: u64,
    /// SIGTERMs that met a process before its handler was installed (just restarted): a kill.
    pub terms_before_handler: u64,
    /// "process SIGNAL" → count.
    pub faults_by_kind: BTreeMap<String, u64>,
    /// Process → times restarted.
    pub restarts: BTreeMap<String, u64>,
    /// The replay service's own accounting.
    pub received: u64,
    pub inserted: u64,
    pub lost: u64,
    /// Copies the service recognised as already held (retries, resends) and did not store.
    pub duplicates: u64,
    /// From the final snapshot: records stored, numbers stored twice, numbers missing inside a
    /// stream, streams (actor starts) seen.
    pub stored: u64,
    pub stored_twice: u64,
    pub gaps: u64,
    pub streams: u64,
    /// Actors that stopped cleanly (SIGTERM or the run's end) and wrote their own account, and how
    /// many of those accounts the snapshot contradicts.
    pub actor_accounts: u64,
    pub accounts_contradicted: u64,
    pub updates_due: u64,
    pub updates_done: u64,
    pub shortfall: u64,
    /// What the learner's restarts can cost at most: per restart, one stage interval of updates
    /// plus the batches in flight.
    pub shortfall_bound: u64,
    pub stages: u64,
    pub stages_loadable: u64,
    pub eval_ok: bool,
    pub leftovers: Vec<String>,
    pub seconds: f64,
}

impl ChaosReport {
    /// Everything the chaos run promises; the first broken promise, if any.
    pub fn check(&self, frames: u64) -> Result<(), String> {
        let checks = [
            (self.faults >= 1, "no fault was injected"),
            (
                self.faults_skipped == 0,
                "the run ended before every planned fault landed (give it more frames)",
            ),
            (self.lost == 0, "the service counted lost transitions"),
            (self.stored_twice == 0, "a transition was stored twice"),
            (self.gaps == 0, "a stream has numbers missing"),
            (
                self.accounts_contradicted == 0,
                "an actor's own account disagrees with the snapshot",
            ),
            (
                self.stored == self.inserted,
                "the snapshot does not hold what the service inserted",
            ),
            (
                self.inserted >= frames,
                "fewer transitions than the budget were inserted",
            ),
            (
                self.updates_done + self.shortfall == self.updates_due,
                "updates done + shortfall != due",
            ),
            (
                self.shortfall <= self.shortfall_bound,
                "the shortfall exceeds what the restarts can cost",
            ),
            (
                self.stages > 0 && self.stages_loadable == self.stages,
                "a stage does not load",
            ),
            (self.eval_ok, "eval stages failed"),
            (self.leftovers.is_empty(), "shared-memory artefacts were left behind"),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            None => Ok(()),
            Some((_, why)) => Err(format!("{why}: {}", serde_json::to_string(self).unwrap())),
        }
    }
}

/// The run's live processes and what the audit needs from the dead ones.
struct Live {
    c: Cluster,
    replay: Proc,
    learner: Proc,
    actors: [Proc; 2],
    /// Clean stops' accounts: (actor id, incarnation, pushed, undelivered).
    accounts: Vec<(u32, u32, u64, u64)>,
    report: ChaosReport,
    verbose: bool,
    /// The learner finished the run and was not restarted after its last fault.
    learner_done: bool,
}

const REAP: Duration = Duration::from_secs(60);

/// Actor 1 pushes over gRPC; both outlast a replay restart (a restored service can take a while).
fn actor_args(id: u32, replay_addr: &str) -> Vec<String> {
    let mut a = vec!["--replay-timeout".to_string(), "120".into()];
    if id == 1 {
        a.extend(["--replay-grpc".to_string(), replay_addr.to_string()]);
    }
    a
}

impl Live {
    fn start(o: &ChaosOptions) -> Live {
        let mut c = Cluster::with_run(&format!("chaos-{}", o.seed), &o.run_toml());
        let replay = c.replay(&strs(&c.snapshot_args(false)));
        let learner = c.learner(&["--replay-timeout", "120"]);
        let actors = [0, 1].map(|id| c.actor(id, &strs(&actor_args(id, &c.replay_addr))));
        Live {
            c,
            replay,
            learner,
            actors,
            accounts: Vec::new(),
            report: ChaosReport {
                seed: o.seed,
                ..Default::default()
            },
            verbose: o.verbose,
            learner_done: false,
        }
    }

    fn proc_mut(&mut self, t: Target) -> &mut Proc {
        match t {
            Target::Replay => &mut self.replay,
            Target::Learner => &mut self.learner,
            Target::IpcActor => &mut self.actors[0],
            Target::GrpcActor => &mut self.actors[1],
        }
    }

    /// Whether the run's last stage (at the budget) is written.
    fn run_finished(&self) -> bool {
        self.c
            .stages()
            .last()
            .is_some_and(|d| algo::stage::Stage::load_meta(d).is_ok_and(|m| m.frames >= m.run.frames))
    }

    /// Inject one fault (`now`: the frames inserted when it lands) and, for a kill or a stop
    /// request, restart the process.
    fn apply(&mut self, f: Fault, now: u64) -> Result<(), String> {
        let key = format!("{} {}", f.target.name(), f.kind.name());
        *self.report.faults_by_kind.entry(key.clone()).or_default() += 1;
        self.report.faults += 1;
        if self.verbose {
            eprintln!("chaos: at {now} frames (planned {}): {key}", f.at);
        }
        let p = self.proc_mut(f.target);
        match f.kind {
            Kind::Stop(ms) => {
                p.signal(libc::SIGSTOP);
                std::thread::sleep(Duration::from_millis(ms));
                p.signal(libc::SIGCONT);
                return Ok(());
            }
            Kind::Kill => p.signal(libc::SIGKILL),
            Kind::Term => p.signal(libc::SIGTERM),
        }
        let (st, log) = p.reap(REAP);
        let full = p.log.lock().unwrap().join("\n");
        let early_term =
            f.kind == Kind::Term && std::os::unix::process::ExitStatusExt::signal(&st) == Some(libc::SIGTERM);
        if self.verbose {
            let last: Vec<&str> = full.lines().rev().take(4).collect();
            eprintln!(
                "chaos:   {} exited {st}; its last lines:\n    {}",
                f.target.name(),
                last.join("\n    ")
            );
        }
        if early_term {
            // It had not installed its handler yet (it was just restarted): SIGTERM's default
            // action, before it did any work. A kill in effect; it has no account to give.
            self.report.terms_before_handler += 1;
        } else if f.kind == Kind::Term && !st.success() {
            return Err(format!(
                "{} did not stop cleanly on SIGTERM ({st:?}):\n{log}",
                f.target.name()
            ));
        } else if f.kind == Kind::Term {
            self.note_account(f.target, &full)?;
        }
        if f.target == Target::Learner && self.run_finished() {
            // It wrote the last stage before the signal landed: nothing to restart.
            self.learner_done = true;
            return Ok(());
        }
        self.restart(f.target);
        Ok(())
    }

    fn restart(&mut self, t: Target) {
        *self.report.restarts.entry(t.name().to_string()).or_default() += 1;
        match t {
            Target::Replay => self.replay = self.c.replay(&strs(&self.c.snapshot_args(true))),
            Target::Learner => match self.c.learner_unless_finished(&["--replay-timeout", "120"]) {
                Some(p) => self.learner = p,
                None => self.learner_done = true,
            },
            Target::IpcActor | Target::GrpcActor => {
                let id = (t == Target::GrpcActor) as u32;
                self.actors[id as usize] = self.c.actor(id, &strs(&actor_args(id, &self.c.replay_addr)));
            }
        }
    }

    /// An actor that stopped cleanly printed its own account (its summary line).
    fn note_account(&mut self, t: Target, log: &str) -> Result<(), String> {
        if !matches!(t, Target::IpcActor | Target::GrpcActor) {
            return Ok(());
        }
        let line = log
            .lines()
            .rev()
            .find_map(|l| l.find("{\"frames\"").map(|i| &l[i..]))
            .ok_or_else(|| format!("{} stopped without its summary line:\n{log}", t.name()))?;
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("summary {line:?}: {e}"))?;
        let n = |k: &str| v[k].as_u64().unwrap_or(0);
        self.accounts.push((
            (t == Target::GrpcActor) as u32,
            n("incarnation") as u32,
            n("pushed"),
            n("undelivered"),
        ));
        Ok(())
    }

    /// Wait until the service has inserted `at` frames (it may be restarting: errors are retried).
    fn wait_frames(&mut self, at: u64, limit: Duration) -> Result<u64, String> {
        let t0 = Instant::now();
        loop {
            match self.c.try_stats() {
                Ok(s) if s.inserted >= at => return Ok(s.inserted),
                _ if t0.elapsed() > limit => {
                    return Err(format!(
                        "the run stalled before {at} frames:\nlearner:\n{}\nreplay:\n{}\nactor 0:\n{}\nactor 1:\n{}",
                        self.learner.tail(15),
                        self.replay.tail(15),
                        self.actors[0].tail(10),
                        self.actors[1].tail(10)
                    ))
                }
                _ => std::thread::sleep(Duration::from_millis(50)),
            }
            if !self.learner.alive() {
                return Err(format!(
                    "the learner exited before {at} frames:\n{}",
                    self.learner.tail(30)
                ));
            }
        }
    }
}

/// Run the chaos run of `o` to its end and audit it. `Err` for a run that could not finish
/// (a process failed, the run stalled); a finished run's promises are checked by
/// [`ChaosReport::check`].
pub fn run(o: &ChaosOptions) -> Result<ChaosReport, String> {
    o.validate()?;
    let t0 = Instant::now();
    replay::ingest::quiet_iceoryx2_logs();
    let before = crate::iceoryx2_artefacts();
    let mut live = Live::start(o);
    let plan = schedule(o.seed, o.frames, o.faults);
    for (i, &f) in plan.iter().enumerate() {
        let now = live.wait_frames(f.at, Duration::from_secs(600))?;
        live.report.max_lag = live.report.max_lag.max(now - f.at);
        if live.run_finished() {
            // The run outpaced the schedule: what is left cannot land mid-run.
            live.report.faults_skipped = (plan.len() - i) as u64;
            break;
        }
        live.apply(f, now)?;
    }
    let mut report = finish(live)?;
    report.leftovers = replay::ingest::leftovers(&before, Duration::from_secs(5));
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// Let the run end, stop the replay service (its final snapshot), and audit.
fn finish(mut live: Live) -> Result<ChaosReport, String> {
    if !live.learner_done {
        let (st, log) = live.learner.reap(Duration::from_secs(900));
        if !st.success() {
            return Err(format!("learner: {st:?}\n{log}"));
        }
    }
    for (i, t) in [Target::IpcActor, Target::GrpcActor].into_iter().enumerate() {
        let (st, log) = live.actors[i].reap(Duration::from_secs(120));
        if !st.success() {
            return Err(format!("{}: {st:?}\n{log}", t.name()));
        }
        let full = live.actors[i].log.lock().unwrap().join("\n");
        live.note_account(t, &full)?;
    }
    let s = live.c.try_stats()?;
    live.replay.signal(libc::SIGTERM);
    let (st, log) = live.replay.reap(REAP);
    if !st.success() {
        return Err(format!("replay: {st:?}\n{log}"));
    }
    let mut r = std::mem::take(&mut live.report);
    (r.received, r.inserted, r.duplicates) = (s.received_ipc + s.received_grpc, s.inserted, s.duplicates);
    r.lost = lost_in(&log);
    audit_snapshot(&live.c, &live.accounts, &mut r)?;
    audit_stages(&live.c, &mut r)?;
    std::fs::remove_dir_all(&live.c.dir).map_err(|e| e.to_string())?;
    Ok(r)
}

/// Every stream in the final snapshot: numbers 0..n each once, and each clean account within it.
fn audit_snapshot(c: &Cluster, accounts: &[(u32, u32, u64, u64)], r: &mut ChaosReport) -> Result<(), String> {
    let bytes = std::fs::read(c.snapshot()).map_err(|e| format!("final snapshot: {e}"))?;
    let (buffer, _) = replay_core::snapshot::decode(&bytes).map_err(|e| format!("final snapshot: {e}"))?;
    let mut streams: BTreeMap<(u32, u32), Vec<u64>> = BTreeMap::new();
    for t in buffer.items() {
        streams.entry((t.actor_id, t.incarnation)).or_default().push(t.seq);
    }
    r.stored = buffer.len() as u64;
    r.streams = streams.len() as u64;
    for seqs in streams.values_mut() {
        seqs.sort_unstable();
        let before = seqs.len() as u64;
        seqs.dedup();
        r.stored_twice += before - seqs.len() as u64;
        r.gaps += seqs.last().map_or(0, |&m| m + 1) - seqs.len() as u64;
    }
    for &(id, inc, pushed, undelivered) in accounts {
        r.actor_accounts += 1;
        let held = streams.get(&(id, inc)).map_or(0, |s| s.len() as u64);
        if held > pushed || held + undelivered < pushed {
            eprintln!("chaos: actor {id} (incarnation {inc}) pushed {pushed}, {undelivered} undelivered; the snapshot holds {held}");
            r.accounts_contradicted += 1;
        }
    }
    Ok(())
}

/// Updates due / done / shortfall of the last stage, every stage loaded, and `eval stages`.
fn audit_stages(c: &Cluster, r: &mut ChaosReport) -> Result<(), String> {
    let stages = c.stages();
    let last = stages.last().ok_or("no stage written")?;
    let m = algo::stage::Stage::load_meta(last).map_err(|e| e.to_string())?;
    r.updates_due = algo::config::updates_due(&m.run, m.frames);
    (r.updates_done, r.shortfall) = (m.updates, m.update_shortfall);
    let restarts = r.restarts.get(Target::Learner.name()).copied().unwrap_or(0);
    r.shortfall_bound = crate::cluster::shortfall_bound(&m.run, restarts);
    r.stages = stages.len() as u64;
    r.stages_loadable = stages.iter().filter(|d| algo::stage::Stage::load(d).is_ok()).count() as u64;
    let out = Command::new(crate::bin("eval"))
        .args(["stages", "--run"])
        .arg(c.run_dir())
        .args(["--episodes", "2", "--threads", "1"])
        .output()
        .map_err(|e| format!("eval: {e}"))?;
    r.eval_ok = out.status.success();
    if !r.eval_ok {
        eprintln!("chaos: eval stages: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

/// The JSON line `deploy/chaos.sh` ends with.
pub fn json_line(r: &ChaosReport) -> String {
    serde_json::to_string(r).unwrap()
}

/// The table for a closing note: one row per fault kind, then the totals.
pub fn table(r: &ChaosReport) -> String {
    let mut t = format!(
        "seed {}: {} faults ({} skipped, landing at most {} frames late; {} SIGTERMs before a handler) in {:.0} s\n",
        r.seed, r.faults, r.faults_skipped, r.max_lag, r.terms_before_handler, r.seconds
    );
    for (k, n) in &r.faults_by_kind {
        t += &format!("  {k:<24} {n}\n");
    }
    let restarts: Vec<String> = r.restarts.iter().map(|(k, n)| format!("{k} {n}")).collect();
    t += &format!("  restarts: {}\n", restarts.join(", "));
    t += &format!(
        "  received {} inserted {} lost {} duplicates refused {} | stored {} twice {} gaps {} streams {} accounts {} contradicted {}\n",
        r.received, r.inserted, r.lost, r.duplicates, r.stored, r.stored_twice, r.gaps, r.streams, r.actor_accounts, r.accounts_contradicted
    );
    t += &format!(
        "  updates due {} done {} shortfall {} (bound {}) | stages {} loadable {} | eval {}\n",
        r.updates_due, r.updates_done, r.shortfall, r.shortfall_bound, r.stages, r.stages_loadable, r.eval_ok
    );
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schedule_is_its_seeds_and_spreads_its_faults() {
        let a = schedule(7, 10_000, 12);
        assert_eq!(a, schedule(7, 10_000, 12));
        assert_ne!(a, schedule(8, 10_000, 12));
        assert_eq!(a.len(), 12);
        assert!(a.windows(2).all(|w| w[0].at <= w[1].at), "{a:?}");
        assert!(a.iter().all(|f| (500..=6_500).contains(&f.at)), "{a:?}");
        let kinds: std::collections::BTreeSet<_> = (0..20)
            .flat_map(|s| schedule(s, 10_000, 12))
            .map(|f| f.kind.name())
            .collect();
        assert_eq!(kinds.len(), 3);
    }
}
