//! The actor's TensorBoard curve (`runs/NAME/tb/actor-K`): one point per window of episodes. The
//! step axis is the run's collected frames as the learner last reported them (made monotone), so
//! the actors' curves line up with the learner's and eval's.
//!
//! Tags: `actor/success_rate`, `actor/collision_rate`, `actor/stuck_rate`, `actor/timeout_rate`
//! (over the window's episodes), `actor/episode_length` (mean decisions), `actor/rl_share` (share
//! of decisions taken by the exploring RL branch, greedy or random), `actor/frames_per_s`,
//! `actor/weights_version` (the version acted with), `actor/version_lag` (newest version received
//! minus the version acted with: 0 while the actor keeps up), `actor/episodes`.

use sim::Outcome;
use std::path::Path;
use std::time::Instant;
use tfevents::{EventWriter, TfEventsError};

/// Default episodes per point.
pub const DEFAULT_WINDOW: u32 = 20;

/// Accumulates one window and writes it.
pub struct ActorTb {
    w: EventWriter,
    window: u32,
    /// Success, collision, stuck, timeout counts in the window.
    outcomes: [u32; 4],
    lengths: u64,
    decisions: u64,
    rl: u64,
    started: Instant,
    step: u64,
    episodes: u64,
}

impl ActorTb {
    pub fn create(dir: &Path, id: u32, window: u32) -> Result<ActorTb, TfEventsError> {
        Ok(ActorTb {
            w: EventWriter::create(dir, &format!("ubrl-actor-{id}"))?,
            window: window.max(1),
            outcomes: [0; 4],
            lengths: 0,
            decisions: 0,
            rl: 0,
            started: Instant::now(),
            step: 0,
            episodes: 0,
        })
    }

    /// One decision; `rl` when the exploring RL branch chose it.
    pub fn decision(&mut self, rl: bool) {
        self.decisions += 1;
        self.rl += rl as u64;
    }

    /// An episode ended after `len` decisions; writes a point when the window is full.
    pub fn episode(&mut self, o: Outcome, len: u64, frames: u64, versions: (u64, u64)) -> Result<(), TfEventsError> {
        let k = match o {
            Outcome::Success => 0,
            Outcome::Collision => 1,
            Outcome::Stuck => 2,
            Outcome::Timeout => 3,
        };
        self.outcomes[k] += 1;
        self.lengths += len;
        self.episodes += 1;
        self.step = self.step.max(frames);
        let n: u32 = self.outcomes.iter().sum();
        if n < self.window {
            return Ok(());
        }
        let (acting, newest) = versions;
        let rate = |i: usize| self.outcomes[i] as f64 / n as f64;
        let v = [
            ("actor/success_rate", rate(0)),
            ("actor/collision_rate", rate(1)),
            ("actor/stuck_rate", rate(2)),
            ("actor/timeout_rate", rate(3)),
            ("actor/episode_length", self.lengths as f64 / n as f64),
            ("actor/rl_share", self.rl as f64 / self.decisions.max(1) as f64),
            (
                "actor/frames_per_s",
                self.decisions as f64 / self.started.elapsed().as_secs_f64().max(1e-9),
            ),
            ("actor/weights_version", acting as f64),
            ("actor/version_lag", newest.saturating_sub(acting) as f64),
            ("actor/episodes", self.episodes as f64),
        ];
        self.w.scalars(self.step, &v)?;
        self.w.flush()?;
        (self.outcomes, self.lengths, self.decisions, self.rl) = ([0; 4], 0, 0, 0);
        self.started = Instant::now();
        Ok(())
    }
}
