//! The learner's TensorBoard curves (`runs/NAME/tb/learner`), written by single-process training and
//! by the distributed learner alike: every `every` updates, the means of those updates' reports and
//! where the run stands. The step axis is collected frames (decisions), as in the actors' and
//! eval's curves, so curves of different processes line up.
//!
//! Tags: `learner/loss` and `learner/loss_head/<e>` (TD loss, Huber, importance-weighted, per
//! head), `learner/abs_td`, `learner/mean_q` and `learner/q_head_variance` (Q(s, a) of the
//! batch: mean, and variance across heads; each over the heads that read the pair,
//! `td::head_reads`), `learner/grad_norm` (before clipping),
//! `learner/is_weight`, `learner/beta`, `learner/updates_per_s`, `learner/version` (= updates
//! made), `learner/replay_size`, `learner/samples_per_insert`,
//! `learner/count_cells`; the distributed learner adds `actors/max_version_lag` and
//! `actors/recent_success`.

use crate::net::StepReport;
use std::path::Path;
use std::time::Instant;
use tfevents::{EventWriter, TfEventsError};

/// Default: a point every 50 updates (a 300k-frame run at replay ratio 0.5 gives ~3,000 points).
pub const DEFAULT_EVERY: u64 = 50;

/// The TensorBoard folder of a run's process (`learner`, `actor-K`, `eval`).
pub fn tb_dir(run_dir: &Path, process: &str) -> std::path::PathBuf {
    run_dir.join("tb").join(process)
}

/// Where the run stands when a point is written.
#[derive(Clone, Copy, Debug, Default)]
pub struct RunPoint {
    pub frames: u64,
    pub updates: u64,
    pub beta: f32,
    pub replay_size: u64,
    pub samples_per_insert: f64,
    pub count_cells: usize,
    /// Distributed only: the largest gap between the published version and an actor's.
    pub max_version_lag: Option<u64>,
    pub recent_success: Option<f64>,
}

/// Sums of the step reports since the last point.
#[derive(Default)]
struct Sums {
    n: u64,
    loss: f64,
    head_loss: Vec<f64>,
    abs_td: f64,
    mean_q: f64,
    q_var: f64,
    grad_norm: f64,
    is_weight: f64,
    /// Shares of the batch the target / online networks ran on at s′ (`td::next_rows`).
    next_target: f64,
    next_online: f64,
}

/// Writes the learner's curve.
pub struct LearnerTb {
    w: EventWriter,
    every: u64,
    sums: Sums,
    last: (Instant, u64),
}

impl LearnerTb {
    /// A new event file under `run_dir/tb/learner`; `None` when `every` is 0 (curves off).
    pub fn create(run_dir: &Path, every: u64, updates: u64) -> Result<Option<LearnerTb>, TfEventsError> {
        if every == 0 {
            return Ok(None);
        }
        let w = EventWriter::create(&tb_dir(run_dir, "learner"), "ubrl-learner")?;
        Ok(Some(LearnerTb {
            w,
            every,
            sums: Sums::default(),
            last: (Instant::now(), updates),
        }))
    }

    /// Add one update's report; true when a point is due (every `every` updates).
    pub fn add(&mut self, r: &StepReport, updates: u64) -> bool {
        let s = &mut self.sums;
        s.n += 1;
        s.loss += r.loss as f64;
        s.head_loss.resize(r.head_loss.len(), 0.0);
        s.head_loss
            .iter_mut()
            .zip(&r.head_loss)
            .for_each(|(a, &b)| *a += b as f64);
        s.abs_td += r.mean_abs_td as f64;
        s.mean_q += r.mean_q as f64;
        s.q_var += r.q_var as f64;
        s.grad_norm += r.grad_norm as f64;
        s.is_weight += r.mean_weight as f64;
        let bsz = r.priorities.len().max(1) as f64;
        s.next_target += r.next_target_rows as f64 / bsz;
        s.next_online += r.next_online_rows as f64 / bsz;
        updates.is_multiple_of(self.every)
    }

    /// Write the point (means since the last one) at `p.frames` and flush it to the file.
    pub fn write(&mut self, p: &RunPoint) -> Result<(), TfEventsError> {
        let s = std::mem::take(&mut self.sums);
        let n = s.n.max(1) as f64;
        let (t, u) = self.last;
        let ups = p.updates.saturating_sub(u) as f64 / t.elapsed().as_secs_f64().max(1e-9);
        self.last = (Instant::now(), p.updates);
        let heads: Vec<String> = (0..s.head_loss.len())
            .map(|e| format!("learner/loss_head/{e}"))
            .collect();
        let mut v: Vec<(&str, f64)> = vec![
            ("learner/loss", s.loss / n),
            ("learner/abs_td", s.abs_td / n),
            ("learner/mean_q", s.mean_q / n),
            ("learner/q_head_variance", s.q_var / n),
            ("learner/grad_norm", s.grad_norm / n),
            ("learner/is_weight", s.is_weight / n),
            ("learner/next_rows/target", s.next_target / n),
            ("learner/next_rows/online", s.next_online / n),
            ("learner/beta", p.beta as f64),
            ("learner/updates_per_s", ups),
            ("learner/version", p.updates as f64),
            ("learner/replay_size", p.replay_size as f64),
            ("learner/samples_per_insert", p.samples_per_insert),
            ("learner/count_cells", p.count_cells as f64),
        ];
        v.extend(heads.iter().zip(&s.head_loss).map(|(t, &l)| (t.as_str(), l / n)));
        if let Some(l) = p.max_version_lag {
            v.push(("actors/max_version_lag", l as f64));
        }
        if let Some(r) = p.recent_success {
            v.push(("actors/recent_success", r));
        }
        self.w.scalars(p.frames, &v)?;
        self.w.flush()
    }
}
