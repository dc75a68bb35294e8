//! The stage boundary of a distributed run: where a (re)started learner begins, when the next
//! stage is due, and writing it.

use super::ServeError;
use algo::config::{updates_due, RunConfig};
use algo::counts::TrainCounts;
use algo::net::Ensemble;
use algo::stage::{stage_dir, stage_dirs, Stage};
use algo::train::{Learner, TrainError};
use proto::learner::ActorReport;
use sim::Config;
use std::path::{Path, PathBuf};

/// The next stage to write, and what the stages before this process already hold.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Boundary {
    pub next_stage: u64,
    wall_before: f64,
    episodes_before: u64,
}

/// Resume from the run's latest stage (it must have been trained with the same configs and be
/// short of the budget), or start a fresh learner.
pub(super) fn resume_or_start(
    scenario: &Config,
    run: &RunConfig,
    run_dir: &Path,
) -> Result<(Learner, Boundary), ServeError> {
    let Some(last) = stage_dirs(run_dir).last().cloned() else {
        let learner = Learner::new(
            Ensemble::new(run.net_config(scenario), run.train, run.seed).map_err(TrainError::from)?,
            TrainCounts::new(run.counts, scenario.obs_dim()).map_err(TrainError::from)?,
        )
        .placed(run)?;
        let b = Boundary {
            next_stage: run.stage_every.min(run.frames),
            wall_before: 0.0,
            episodes_before: 0,
        };
        return Ok((learner, b));
    };
    let refuse = |reason: String| ServeError::Resume {
        path: last.display().to_string(),
        reason,
    };
    let stage = Stage::load(&last).map_err(refuse)?;
    if !stage.meta.run.same_run_as(run) || stage.meta.scenario != *scenario {
        return Err(refuse("the stage was trained with a different config".into()));
    }
    if stage.meta.frames >= run.frames {
        return Err(ServeError::Config(format!(
            "{} already reached the {}-frame budget",
            run_dir.display(),
            run.frames
        )));
    }
    let m = &stage.meta;
    tracing::info!(
        "resuming from {} ({} frames, {} updates)",
        last.display(),
        m.frames,
        m.updates
    );
    let b = Boundary {
        next_stage: (m.frames + run.stage_every).min(run.frames),
        wall_before: m.wall_time_s,
        episodes_before: m.episodes,
    };
    Ok((Learner::from_stage(stage).placed(run)?, b))
}

/// Stage `next` is written once `frames ≥ next` and the learner has made `updates_due(next)`
/// updates; or, once the budget is collected, when the sampler has drawn everything the replay's
/// count allows and no batch is left in the prefetch queue (a restarted learner's shortfall).
pub(super) fn stage_due(
    run: &RunConfig,
    next: u64,
    frames: u64,
    updates: u64,
    sampled_batches: u64,
    queue_empty: bool,
) -> bool {
    let starved = frames >= run.frames && sampled_batches >= updates_due(run, run.frames) && queue_empty;
    frames >= next && (updates >= updates_due(run, next) || starved)
}

impl Boundary {
    /// Give up on stage `next_stage` (it could not be written) and aim at the one after it.
    pub fn skip(&mut self, run: &RunConfig) {
        self.next_stage = (self.next_stage + run.stage_every).min(run.frames);
    }

    /// Write stage `next_stage` (logging any shortfall) and move on. Returns its folder and whether
    /// it was the run's last.
    pub fn write(
        &mut self,
        learner: &Learner,
        (run_dir, run, scenario): (&Path, &RunConfig, &Config),
        reports: &[ActorReport],
        wall_s: f64,
    ) -> Result<(PathBuf, bool), TrainError> {
        let (stage, due) = (self.next_stage, updates_due(run, self.next_stage));
        if learner.net.updates < due {
            tracing::warn!(
                "stage {stage}: {} updates of the {due} due (restarted learner: {} batches the previous one drew were never applied)",
                learner.net.updates,
                due - learner.net.updates
            );
        }
        let dir = stage_dir(run_dir, stage);
        let episodes = reports.iter().map(|a| a.episodes).sum::<u64>();
        let meta = learner.stage_meta(
            stage,
            episodes.max(self.episodes_before),
            self.wall_before + wall_s,
            super::rpc::recent_success(reports).unwrap_or(0.0),
            run,
            scenario,
        );
        learner.write_stage(&dir, &meta)?;
        tracing::info!("stage {} written ({} updates)", dir.display(), learner.net.updates);
        let last = stage >= run.frames;
        if !last {
            self.next_stage = (stage + run.stage_every).min(run.frames);
        }
        Ok((dir, last))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run() -> RunConfig {
        RunConfig {
            frames: 1000,
            learning_starts: 100,
            replay_ratio: 0.5,
            ..Default::default()
        }
    }

    #[test]
    fn a_stage_waits_for_its_frames_and_its_updates() {
        let r = run();
        let due = updates_due(&r, 500);
        assert!(!stage_due(&r, 500, 499, due, 0, true), "frames not yet in");
        assert!(
            !stage_due(&r, 500, 600, due - 1, 0, true),
            "one update short, budget not collected"
        );
        assert!(stage_due(&r, 500, 600, due, 0, false));
    }

    #[test]
    fn a_starved_learner_writes_the_last_stage_short_only_once_nothing_is_left() {
        let r = run();
        let all = updates_due(&r, r.frames);
        assert!(
            !stage_due(&r, 1000, 1000, all - 5, all - 1, true),
            "the sampler can still draw"
        );
        assert!(
            !stage_due(&r, 1000, 1000, all - 5, all, false),
            "a batch is still queued"
        );
        assert!(stage_due(&r, 1000, 1000, all - 5, all, true));
    }

    #[test]
    fn a_fresh_run_starts_at_the_first_stage_and_a_finished_one_refuses_to_resume() {
        let dir = std::env::temp_dir().join(format!("ubrl-boundary-{}", std::process::id()));
        let (sc, r) = (
            Config::default(),
            RunConfig {
                frames: 1000,
                stage_every: 400,
                ..Default::default()
            },
        );
        let (learner, mut b) = resume_or_start(&sc, &r, &dir).unwrap();
        assert_eq!(b.next_stage, 400);
        for want in [400, 800, 1000] {
            let (d, last) = b.write(&learner, (&dir, &r, &sc), &[], 1.0).unwrap();
            assert!(d.ends_with(stage_dir(&dir, want).file_name().unwrap()));
            assert_eq!(last, want == 1000);
        }
        let resumed = resume_or_start(&sc, &r, &dir).map(|_| ()).unwrap_err().to_string();
        assert!(resumed.contains("already reached"), "{resumed}");
        let other = RunConfig {
            frames: 2000,
            ..r.clone()
        };
        let differs = resume_or_start(&sc, &other, &dir).map(|_| ()).unwrap_err().to_string();
        assert!(differs.contains("different config"), "{differs}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
