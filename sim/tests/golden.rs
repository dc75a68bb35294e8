//! Golden digests: the baseline's outcomes and the state-hash digest of a fixed set of open-traffic
//! and case-library episodes, pinned. A change to the simulator's dynamics, the planner or the
//! library moves them; such a change must be on purpose, with the new pins and the reason recorded
//! in `docs/experiments.md`.

use sim::{digest, episode_seed, run_episode, Baseline, Config, Outcome, Scenario};

/// (one letter per episode: Success, Collision, stucK, Timeout; the digest in hex).
fn fingerprint(sc: &Scenario, keys: impl Iterator<Item = u64>) -> (String, String) {
    let results: Vec<_> = keys.map(|k| run_episode(sc, k, &mut Baseline)).collect();
    let letters = results
        .iter()
        .map(|r| match r.outcome {
            Outcome::Success => 'S',
            Outcome::Collision => 'C',
            Outcome::Stuck => 'K',
            Outcome::Timeout => 'T',
        })
        .collect();
    (letters, format!("{:016x}", digest(results.iter().map(|r| r.hash))))
}

const CHANGED: &str =
    "the simulator's behaviour changed: if on purpose, pin the new values and record why in docs/experiments.md";

#[test]
fn open_traffic_episodes_keep_their_pinned_digest() {
    let sc = Scenario::new(Config::default());
    let got = fingerprint(&sc, (0..24).map(|i| episode_seed(20_261_217, i)));
    assert_eq!(got, (OPEN_OUTCOMES.to_string(), OPEN_DIGEST.to_string()), "{CHANGED}");
}

#[test]
fn case_library_episodes_keep_their_pinned_digest() {
    let cfg = Config::from_toml(include_str!("../../deploy/scenario-cases.toml")).unwrap();
    let sc = Scenario::new(cfg);
    // Spread over the library: every 55th case of the 1,320.
    let got = fingerprint(&sc, (0..24).map(|i| i * 55));
    assert_eq!(got, (CASE_OUTCOMES.to_string(), CASE_DIGEST.to_string()), "{CHANGED}");
}

// Pinned 2026-12-17 (session 15) from the tree of that day.
const OPEN_OUTCOMES: &str = "SSSSSSKSSKSKSSSSSSKSSSSS";
const OPEN_DIGEST: &str = "03c02343befda348";
const CASE_OUTCOMES: &str = "SSSSSSSSSSCCKSSSSSSSSSSS";
const CASE_DIGEST: &str = "f2436950fce43783";
