//! The distributed learner's Prometheus metrics (`learner serve --metrics ADDR`): totals and gauges
//! read from the service's state at every scrape, and the update-time histogram recorded as it
//! trains. The only module of the learner that names a metric.
//!
//! Names: `ubrl_learner_updates_total`, `ubrl_learner_version`, `ubrl_learner_frames`,
//! `ubrl_learner_frames_budget`, `ubrl_learner_stages_written_total`, `ubrl_learner_subscribers`
//! (weight-stream gRPC clients connected), `ubrl_learner_actors` (actors reporting),
//! `ubrl_learner_max_version_lag`, `ubrl_learner_refused_total{code}`,
//! `ubrl_learner_stage_write_failures_total`,
//! `ubrl_learner_update_seconds` (histogram), `ubrl_learner_batch_wait_seconds` (histogram: time
//! the loop waited for a sampled batch), `ubrl_learner_batch_rows_total` (transitions trained on)
//! and `ubrl_learner_next_rows_total{network}` (of those, the next states the `target` and `online`
//! networks ran on: `algo::td::next_rows`), `ubrl_learner_publish_seconds` (histogram: building a
//! weight message on the training thread) and `ubrl_learner_weights_bytes{part}` (the last
//! message's `ensemble` and `counts`, what every subscriber is sent each time).

use super::rpc::Shared;
use std::sync::Arc;
use std::time::Duration;

/// What a scrape reads first.
pub(super) fn refresh(shared: Arc<Shared>) -> telemetry::Refresh {
    Arc::new(move || {
        let s = shared.status.lock().unwrap().clone();
        metrics::counter!("ubrl_learner_updates_total").absolute(s.updates);
        metrics::gauge!("ubrl_learner_version").set(s.version as f64);
        metrics::gauge!("ubrl_learner_frames").set(s.frames as f64);
        metrics::gauge!("ubrl_learner_frames_budget").set(s.frames_budget as f64);
        metrics::counter!("ubrl_learner_stages_written_total").absolute(s.stages_written);
        metrics::counter!("ubrl_learner_stage_write_failures_total").absolute(s.stage_write_failures);
        metrics::gauge!("ubrl_learner_subscribers").set(shared.subscribers() as f64);
        let reports = shared.reports();
        metrics::gauge!("ubrl_learner_actors").set(reports.len() as f64);
        let lag = super::rpc::max_version_lag(&reports, s.version).unwrap_or(0);
        metrics::gauge!("ubrl_learner_max_version_lag").set(lag as f64);
        for (code, n) in shared.refusals_by_code() {
            metrics::counter!("ubrl_learner_refused_total", "code" => code).absolute(n);
        }
    })
}

pub(super) fn update_took(d: Duration) {
    metrics::histogram!("ubrl_learner_update_seconds").record(d.as_secs_f64());
}

/// One update's rows: the batch, and the next states each network ran on.
pub(super) fn rows(r: &algo::net::StepReport) {
    metrics::counter!("ubrl_learner_batch_rows_total").increment(r.priorities.len() as u64);
    metrics::counter!("ubrl_learner_next_rows_total", "network" => "target").increment(r.next_target_rows as u64);
    metrics::counter!("ubrl_learner_next_rows_total", "network" => "online").increment(r.next_online_rows as u64);
}

/// One weight message built (`d`, on the training thread), with its two large parts' sizes.
pub(super) fn published(d: Duration, ensemble: usize, counts: usize) {
    metrics::histogram!("ubrl_learner_publish_seconds").record(d.as_secs_f64());
    metrics::gauge!("ubrl_learner_weights_bytes", "part" => "ensemble").set(ensemble as f64);
    metrics::gauge!("ubrl_learner_weights_bytes", "part" => "counts").set(counts as f64);
}

pub(super) fn batch_wait(d: Duration) {
    metrics::histogram!("ubrl_learner_batch_wait_seconds").record(d.as_secs_f64());
}
