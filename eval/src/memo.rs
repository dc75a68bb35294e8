//! Episodes this evaluation process has already run, so that its steps share them instead of
//! running them again: `eval protocol`'s `stages` step and both sweeps want the same baseline and
//! the last stage's UBRL at its own thresholds, and `protocol --follow` evaluates every stage while
//! training goes on, leaving the `stages` steps only what is not yet known.
//!
//! An evaluation is deterministic (every episode from its seed, batch policies deciding as they
//! would alone), so a remembered result *is* the result. The key holds everything that decides
//! the episodes: the scenario config (the world applied), the policy (its stage, named by folder
//! and by the bytes of its `meta.json` and the sizes of its tensor and count files, and UBRL's
//! parameters), the episode count and the base seed. Only this process remembers, so the code
//! that ran them is the code that asks.

use sim::EpisodeSummary;
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

/// A stage, as the memo tells stages apart.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct StageId {
    dir: PathBuf,
    meta: Vec<u8>,
    files: Vec<u64>,
}

impl StageId {
    /// The stage in `dir` as it is now (a stage rewritten under the same name is another stage).
    pub fn of(dir: &Path) -> std::io::Result<StageId> {
        let meta = std::fs::read(dir.join("meta.json"))?;
        let files = ["ensemble.safetensors", "counts.bin"]
            .iter()
            .map(|f| std::fs::metadata(dir.join(f)).map(|m| m.len()).unwrap_or(0))
            .collect();
        Ok(StageId {
            dir: dir.to_path_buf(),
            meta,
            files,
        })
    }
}

/// Which policy drove the episodes.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Policy {
    Baseline,
    Drl(StageId),
    /// UBRL with its parameters (as JSON, so every field takes part).
    Ubrl(StageId, String),
}

impl Policy {
    pub fn ubrl(stage: StageId, params: &algo::ubrl::UbrlParams) -> Policy {
        Policy::Ubrl(stage, serde_json::to_string(params).expect("UBRL parameters serialise"))
    }
}

/// A scenario config (the world applied), as the memo tells them apart: a 64-bit hash and the
/// length of its JSON (the case library is in it). Made once per scenario, not per lookup.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ScenarioId(u64, usize);

impl ScenarioId {
    pub fn of(cfg: &sim::Config) -> ScenarioId {
        let json = serde_json::to_string(cfg).expect("scenario configs serialise");
        let mut h = std::collections::hash_map::DefaultHasher::new();
        json.hash(&mut h);
        ScenarioId(h.finish(), json.len())
    }
}

/// Everything that decides an evaluation's episodes.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Key {
    scenario: ScenarioId,
    policy: Policy,
    episodes: usize,
    seed: u64,
}

impl Key {
    pub fn new(scenario: ScenarioId, policy: Policy, episodes: usize, seed: u64) -> Key {
        Key {
            scenario,
            policy,
            episodes,
            seed,
        }
    }
}

/// One evaluation's episodes, with what its policy counted.
#[derive(Clone, Debug)]
pub struct Ran {
    pub episodes: Vec<EpisodeSummary>,
    /// Wall time of the run that produced them (a remembered result keeps its original time).
    pub wall_s: f64,
    /// UBRL's share of RL decisions and of decisions whose baseline pair reached n_thres.
    pub ubrl_shares: Option<(f64, f64)>,
    /// What the run recorded along its episodes, for `eval calibrate` to score a stage on them.
    pub trace: Option<Trace>,
}

/// What a run recorded along its episodes beyond their summaries, episode by episode.
#[derive(Clone, Debug)]
pub enum Trace {
    /// The heads' mean Q of each action taken (DRL's runs).
    QTaken(Vec<Vec<f32>>),
    /// Each decision's observation and action (the baseline's runs: no stage decides them, so
    /// every stage's calibration reads the same ones).
    States(Vec<EpisodeStates>),
}

/// One episode's observations (rows of the scenario's observation length) and actions.
pub type EpisodeStates = (Vec<f32>, Vec<u8>);

impl Ran {
    /// Time `run`, which returns the episodes and UBRL's shares (`None` for other policies).
    pub fn timed(run: impl FnOnce() -> (Vec<EpisodeSummary>, Option<(f64, f64)>)) -> Ran {
        let t = std::time::Instant::now();
        let (episodes, ubrl_shares) = run();
        Ran {
            episodes,
            wall_s: t.elapsed().as_secs_f64(),
            ubrl_shares,
            trace: None,
        }
    }
}

fn table() -> &'static Mutex<HashMap<Key, Arc<Ran>>> {
    static T: OnceLock<Mutex<HashMap<Key, Arc<Ran>>>> = OnceLock::new();
    T.get_or_init(Default::default)
}

/// The episodes of `key`: remembered, or run by `compute` and remembered. Returns them and whether
/// they were remembered.
pub fn run(key: Key, compute: impl FnOnce() -> Ran) -> (Arc<Ran>, bool) {
    if let Some(r) = table().lock().unwrap().get(&key) {
        return (r.clone(), true);
    }
    // Computed outside the lock: evaluations take minutes, and callers run one at a time.
    let r = Arc::new(compute());
    table().lock().unwrap().insert(key, r.clone());
    (r, false)
}

/// Whether `key`'s episodes are remembered.
pub fn has(key: &Key) -> bool {
    table().lock().unwrap().contains_key(key)
}

/// `key`'s episodes, if remembered.
pub fn get(key: &Key) -> Option<Arc<Ran>> {
    table().lock().unwrap().get(key).cloned()
}

/// Remember episodes computed together with others (a forked sweep), under `key`.
pub fn remember(key: Key, ran: Ran) {
    table().lock().unwrap().insert(key, Arc::new(ran));
}

/// How many evaluations are remembered (tests, progress lines).
pub fn len() -> usize {
    table().lock().unwrap().len()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ran(n: usize) -> Ran {
        Ran {
            episodes: (0..n)
                .map(|i| EpisodeSummary {
                    seed: i as u64,
                    outcome: sim::Outcome::Success,
                    steps: 1,
                    sim_time: 0.5,
                    hash: i as u64,
                })
                .collect(),
            wall_s: 1.0,
            ubrl_shares: None,
            trace: None,
        }
    }

    /// The same key is computed once; a different episode count, seed, scenario or policy is
    /// another evaluation.
    #[test]
    fn a_key_runs_once_and_every_part_of_it_counts() {
        let cfg = sim::Config::default();
        let mut other = cfg.clone();
        other.sim.time_limit += 1.0;
        let k = |c: &sim::Config, p: Policy, e, s| Key::new(ScenarioId::of(c), p, e, s);
        let (a, hit) = run(k(&cfg, Policy::Baseline, 3, 7), || ran(3));
        assert!(!hit);
        let (b, hit) = run(k(&cfg, Policy::Baseline, 3, 7), || panic!("remembered, not run again"));
        assert!(hit && Arc::ptr_eq(&a, &b));
        for key in [
            k(&cfg, Policy::Baseline, 4, 7),
            k(&cfg, Policy::Baseline, 3, 8),
            k(&other, Policy::Baseline, 3, 7),
        ] {
            assert!(!run(key, || ran(1)).1);
        }
    }

    /// A stage is told apart by its folder and by its files as they are now.
    #[test]
    fn a_rewritten_stage_is_another_stage() {
        let dir = std::env::temp_dir().join(format!("ubrl-memo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("meta.json"), b"{\"frames\": 1}").unwrap();
        std::fs::write(dir.join("counts.bin"), b"abc").unwrap();
        let first = StageId::of(&dir).unwrap();
        assert_eq!(first, StageId::of(&dir).unwrap());
        std::fs::write(dir.join("counts.bin"), b"abcd").unwrap();
        let grown = StageId::of(&dir).unwrap();
        std::fs::write(dir.join("meta.json"), b"{\"frames\": 2}").unwrap();
        let rewritten = StageId::of(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_ne!(first, grown);
        assert_ne!(grown, rewritten);
        let p = algo::ubrl::UbrlParams::default();
        let mut q = p;
        q.n_thres += 1;
        assert_ne!(Policy::ubrl(first.clone(), &p), Policy::ubrl(first, &q));
    }
}
